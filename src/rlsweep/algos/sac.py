"""Soft Actor-Critic (Haarnoja et al., 2018) for continuous actions: the maths.

CleanRL's ``sac_continuous_action.py``, one member at a time: a tanh-squashed diagonal
Gaussian actor (``obs -> H -> ReLU -> H -> ReLU -> (mean, log std)``, the log std squashed
into [-5, 2]), twin Q critics on ``(obs, action)`` with Polyak-averaged targets (``tau``),
the entropy temperature ``alpha`` learned towards a target entropy of ``-action_dim``
(``autotune``) or fixed, and a uniform replay buffer. Until ``learning_starts`` steps the
member acts uniformly at random in the action box; from then on it samples its policy and
takes one update per environment step:

    y = r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s')),  a' ~ pi(s')
    L_Q = sum_i mean (Q_i(s, a) - y)^2
    L_pi = mean (alpha log pi(a~|s) - min_i Q_i(s, a~)),  a~ ~ pi(s)
    L_alpha = mean (-log_alpha (log pi(a~|s) - action_dim))

The actor and the temperature learn on every update (CleanRL updates them on every
``policy_frequency``-th update that many times over, the same count). Actions map from
the tanh's [-1, 1] to the box ``[static.action_low, static.action_high]``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rlsweep.algos.dqn import Replay, Transition, replay_add, replay_sample

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
ADAM = optax.scale_by_adam()
METRICS = ("losses/q_loss", "losses/actor_loss", "losses/alpha", "losses/q_mean")


class Actor(nn.Module):
    hidden_dim: int
    action_dim: int

    @nn.compact
    def __call__(self, obs):
        x = nn.relu(nn.Dense(self.hidden_dim)(obs))
        x = nn.relu(nn.Dense(self.hidden_dim)(x))
        mean = nn.Dense(self.action_dim)(x)
        log_std = jnp.tanh(nn.Dense(self.action_dim)(x))
        return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1.0)


class Critic(nn.Module):
    hidden_dim: int

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        x = nn.relu(nn.Dense(self.hidden_dim)(x))
        x = nn.relu(nn.Dense(self.hidden_dim)(x))
        return nn.Dense(1)(x)[..., 0]


class Agent(struct.PyTreeNode):
    params: dict  # {"actor", "q1", "q2"}
    target: dict  # {"q1", "q2"}
    log_alpha: jax.Array
    opt: dict  # Adam states of "actor", "q" (both critics) and "alpha"
    replay: Replay  # DQN's uniform circular buffer, of float32 actions [action_dim]
    steps: jax.Array  # int32, environment steps observed


def _box(static):
    low, high = jnp.asarray(static.action_low), jnp.asarray(static.action_high)
    return (high - low) / 2.0, (high + low) / 2.0


def init(static, key, hp) -> Agent:
    k_a, k_1, k_2 = jax.random.split(key, 3)
    obs = jnp.zeros((1, static.obs_dim), jnp.float32)
    act = jnp.zeros((1, static.action_dim), jnp.float32)
    critic = Critic(static.hidden_dim)
    params = {
        "actor": Actor(static.hidden_dim, static.action_dim).init(k_a, obs),
        "q1": critic.init(k_1, obs, act),
        "q2": critic.init(k_2, obs, act),
    }
    log_alpha = jnp.log(hp["alpha"])
    n, d, a = static.buffer_size, static.obs_dim, static.action_dim
    zeros = jnp.zeros((n,), jnp.float32)
    data = Transition(
        jnp.zeros((n, d), jnp.float32), jnp.zeros((n, a), jnp.float32), zeros,
        jnp.zeros((n, d), jnp.float32), zeros,
    )  # fmt: skip
    replay = Replay(data=data, size=jnp.int32(0), ptr=jnp.int32(0))
    opt = {
        "actor": ADAM.init(params["actor"]),
        "q": ADAM.init((params["q1"], params["q2"])),
        "alpha": ADAM.init(log_alpha),
    }
    target = {"q1": params["q1"], "q2": params["q2"]}
    return Agent(params, target, log_alpha, opt, replay, jnp.int32(0))


def sample_action(static, actor_params, obs, key):
    """``(action in the box, log pi(action | obs))`` of the squashed Gaussian."""
    mean, log_std = Actor(static.hidden_dim, static.action_dim).apply(actor_params, obs)
    std = jnp.exp(log_std)
    x = mean + std * jax.random.normal(key, mean.shape)
    y = jnp.tanh(x)
    scale, bias = _box(static)
    logp = -0.5 * ((x - mean) / std) ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    logp = (logp - jnp.log(scale * (1.0 - y**2) + 1e-6)).sum(-1)
    return y * scale + bias, logp


def act(static, agent: Agent, obs, key, hp):
    """One action [action_dim]: uniform in the box before ``learning_starts``, then a
    sample of the policy."""
    k_uniform, k_policy = jax.random.split(key)
    scale, bias = _box(static)
    uniform = bias + scale * jax.random.uniform(k_uniform, (static.action_dim,), minval=-1.0)
    sampled, _ = sample_action(static, agent.params["actor"], obs[None], k_policy)
    return jnp.where(agent.steps < hp["learning_starts"], uniform, sampled[0])


def greedy(static, params, obs):
    """The squashed mean, in the box: obs [..., obs_dim] -> [..., action_dim]."""
    mean, _ = Actor(static.hidden_dim, static.action_dim).apply(params["actor"], obs)
    scale, bias = _box(static)
    return jnp.tanh(mean) * scale + bias


def observe(agent: Agent, step) -> Agent:
    t = Transition(step.obs, step.action, step.reward, step.next_obs, step.terminated)
    return agent.replace(replay=replay_add(agent.replay, t), steps=agent.steps + 1)


def _adam(params, opt, grads, lr):
    updates, opt = ADAM.update(grads, opt)
    return jax.tree.map(lambda p, u: p - lr * u, params, updates), opt


def learn(static, agent: Agent, key, hp):
    """One update from a uniform minibatch: the critics, then the actor and the
    temperature on the critics' new values, then the targets' Polyak step."""
    k_idx, k_next, k_pi = jax.random.split(key, 3)
    obs, action, reward, next_obs, terminated = replay_sample(
        agent.replay, k_idx, static.batch_size
    )
    critic = Critic(static.hidden_dim)
    alpha = jnp.exp(agent.log_alpha)
    p = agent.params

    next_a, next_logp = sample_action(static, p["actor"], next_obs, k_next)
    q_next = jnp.minimum(
        critic.apply(agent.target["q1"], next_obs, next_a),
        critic.apply(agent.target["q2"], next_obs, next_a),
    )
    y = reward + hp["gamma"] * (1.0 - terminated) * (q_next - alpha * next_logp)
    y = jax.lax.stop_gradient(y)

    def q_loss(qs):
        q1, q2 = (critic.apply(q, obs, action) for q in qs)
        return ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean(), q1.mean()

    (lq, q_mean), g = jax.value_and_grad(q_loss, has_aux=True)((p["q1"], p["q2"]))
    (q1, q2), q_opt = _adam((p["q1"], p["q2"]), agent.opt["q"], g, hp["lr_q"])

    def actor_loss(actor_params):
        a, logp = sample_action(static, actor_params, obs, k_pi)
        q = jnp.minimum(critic.apply(q1, obs, a), critic.apply(q2, obs, a))
        return (alpha * logp - q).mean(), logp

    (la, logp), g = jax.value_and_grad(actor_loss, has_aux=True)(p["actor"])
    actor, actor_opt = _adam(p["actor"], agent.opt["actor"], g, hp["lr_policy"])

    target_entropy = -float(static.action_dim)
    g_alpha = -(jax.lax.stop_gradient(logp) + target_entropy).mean()
    tuned, alpha_opt = _adam(agent.log_alpha, agent.opt["alpha"], g_alpha, hp["lr_q"])
    log_alpha = jnp.where(hp["autotune"] > 0, tuned, agent.log_alpha)

    tau = hp["tau"]
    polyak = lambda t, o: jax.tree.map(lambda a, b: (1.0 - tau) * a + tau * b, t, o)  # noqa: E731
    target = {"q1": polyak(agent.target["q1"], q1), "q2": polyak(agent.target["q2"], q2)}
    opt = {"actor": actor_opt, "q": q_opt, "alpha": alpha_opt}
    new = agent.replace(
        params={"actor": actor, "q1": q1, "q2": q2}, target=target, log_alpha=log_alpha, opt=opt
    )
    metrics = dict(zip(METRICS, (lq, la, jnp.exp(log_alpha), q_mean)))
    return new, metrics
