"""PPO with the clipped surrogate (Schulman et al., 2017), discrete or continuous actions.

One member steps ``E`` environment copies (``num_envs``, the engine's lanes). Its agent
stores a rollout of ``N`` steps of every copy (``num_steps``); when the rollout is full it
learns: GAE(lambda) advantages, then ``update_epochs`` epochs of ``num_minibatches``
shuffled minibatches of the ``N * E`` transitions, each one Adam step on

    L = -min(r A, clip(r, 1 - eps, 1 + eps) A) + c_v L_V - c_e H[pi],

with ``r = pi(a|s) / pi_old(a|s)``, the value loss ``L_V = 1/2 (V(s) - R)^2`` (clipped as
the surrogate is with ``clip_vloss``), the gradient's global norm clipped to
``max_grad_norm`` and, with ``anneal_lr``, the learning rate ``lr * max(0, 1 - t / T)`` at
the member's environment step ``t`` (``T = anneal_steps``).

Everything the update needs of the rollout's policy (old log-probabilities, old values)
is computed at the start of ``learn`` from the parameters that collected it, which have
not changed since; so the rollout stores only what the environment gave: observations,
actions, rewards, terminations, episode ends and the TRUE next observations. The last
make truncation right: the TD error of every step bootstraps from ``V(s')`` of its own
next observation unless ``s'`` is terminal, so a time limit is not a terminal state, and
an episode end (terminal or not) cuts the GAE recursion.

The networks are CleanRL's ``ppo.py``: separate actor and critic, ``obs -> H -> tanh ->
H -> tanh -> out``, orthogonal initialisation (gain sqrt 2, the actor's output 0.01, the
critic's 1), zero biases. Discrete actions (``static.n_actions``) are drawn from the
actor's logits; continuous ones (``static.action_dim``, a Box) as CleanRL's
``ppo_continuous_action.py`` draws them: a diagonal Gaussian with the actor's output as
its mean and a state-independent log standard deviation (``params["log_std"]``, starting
at 0), the sampled action stored unclipped (the engine clips what the environment gets)
and the greedy action the mean.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from rlsweep.networks import cnn_shape, compute_dtype, matmul, torso

ADAM = optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-5)  # CleanRL's and SB3's eps
METRICS = (
    "losses/policy_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/clipfrac",
)


class Torso(nn.Module):
    hidden_dim: int
    out_dim: int
    out_scale: float
    dtype: Any = None  # the products' input dtype (networks.compute_dtype); None: float32
    obs_shape: tuple[int, ...] | None = None  # ``torso = "cnn"``: convolve this image first

    @nn.compact
    def __call__(self, x):
        dot = {} if self.dtype is None else {"dot_general": _bf16_dot_general}
        dense = lambda n, s: nn.Dense(  # noqa: E731
            n, kernel_init=nn.initializers.orthogonal(s), bias_init=nn.initializers.zeros, **dot
        )
        x = torso(x, self.obs_shape)
        x = jnp.tanh(dense(self.hidden_dim, np.sqrt(2))(x))
        x = jnp.tanh(dense(self.hidden_dim, np.sqrt(2))(x))
        return dense(self.out_dim, self.out_scale)(x)


def _bf16_dot_general(x, kernel, dims, precision=None, preferred_element_type=None):
    """Flax ``Dense``'s product (``x @ kernel``, kernel ``[in, out]``) through
    ``networks.matmul``: bfloat16 inputs, float32 accumulation, forward and backward."""
    assert dims == (((x.ndim - 1,), (0,)), ((), ())), dims
    return matmul(x, kernel.T, jnp.bfloat16)


def continuous(static) -> bool:
    """Whether the actions are a Box (``static.action_dim``) rather than Discrete."""
    return getattr(static, "action_dim", 0) > 0


def actor(static) -> Torso:
    out = static.action_dim if continuous(static) else static.n_actions
    return Torso(static.hidden_dim, out, 0.01, _dtype(static), cnn_shape(static))


def critic(static) -> Torso:
    return Torso(static.hidden_dim, 1, 1.0, _dtype(static), cnn_shape(static))


def _dtype(static):
    return compute_dtype(getattr(static, "precision", "fp32"))


class Rollout(NamedTuple):
    obs: jax.Array  # [N, E, obs_dim]
    action: jax.Array  # [N, E] int32, or [N, E, action_dim] float32
    reward: jax.Array  # [N, E]
    next_obs: jax.Array  # [N, E, obs_dim] the true next observation (before any reset)
    terminated: jax.Array  # [N, E] 1.0 at a terminal state
    done: jax.Array  # [N, E] 1.0 where the episode ended (terminal or truncated)


class PPOState(NamedTuple):
    params: dict  # {"actor": ..., "critic": ...}
    opt_state: optax.ScaleByAdamState
    rollout: Rollout
    t: jax.Array  # int32, steps stored in the rollout
    steps: jax.Array  # int32, the member's environment steps learned from (for the anneal)


def init(static, key, hp) -> PPOState:
    k_a, k_c = jax.random.split(key)
    obs = jnp.zeros((static.obs_dim,), jnp.float32)
    params = {
        "actor": actor(static).init(k_a, obs)["params"],
        "critic": critic(static).init(k_c, obs)["params"],
    }
    n, e, d = static.num_steps, static.num_envs, static.obs_dim
    if continuous(static):
        params["log_std"] = jnp.zeros((static.action_dim,), jnp.float32)
        actions = jnp.zeros((n, e, static.action_dim), jnp.float32)
    else:
        actions = jnp.zeros((n, e), jnp.int32)
    zeros = jnp.zeros((n, e), jnp.float32)
    rollout = Rollout(
        jnp.zeros((n, e, d), jnp.float32), actions, zeros,
        jnp.zeros((n, e, d), jnp.float32), zeros, zeros,
    )  # fmt: skip
    return PPOState(params, ADAM.init(params), rollout, jnp.int32(0), jnp.int32(0))


def logits_of(static, params, obs):
    return actor(static).apply({"params": params["actor"]}, obs)


def value_of(static, params, obs):
    return critic(static).apply({"params": params["critic"]}, obs)[..., 0]


def act(static, agent: PPOState, obs, key):
    """Sample one action per lane from the policy: obs [E, d] -> [E] int32, or
    [E, action_dim] float32 for continuous actions."""
    out = logits_of(static, agent.params, obs)
    if continuous(static):
        noise = jax.random.normal(key, out.shape, jnp.float32)
        return out + jnp.exp(agent.params["log_std"]) * noise
    return jax.random.categorical(key, out).astype(jnp.int32)


def greedy(static, params, obs):
    if continuous(static):
        return logits_of(static, params, obs)  # the Gaussian's mean
    return jnp.argmax(logits_of(static, params, obs), axis=-1).astype(jnp.int32)


LOG_SQRT_2PI = 0.5 * float(np.log(2.0 * np.pi))


def gaussian_log_prob(mean, log_std, action):
    """Log-density of ``action`` under the diagonal Gaussian, summed over its dimensions."""
    z = (action - mean) * jnp.exp(-log_std)
    return (-0.5 * z * z - log_std - LOG_SQRT_2PI).sum(-1)


def gaussian_entropy(log_std, batch_shape):
    """The diagonal Gaussian's entropy, the same for every observation."""
    return jnp.broadcast_to((0.5 + LOG_SQRT_2PI + log_std).sum(), batch_shape)


def log_prob(static, params, obs, action):
    """The log-probability of ``action`` under the policy at ``obs``, and the policy's
    entropy there, per observation (any leading axes)."""
    logits = logits_of(static, params, obs)
    if continuous(static):
        logp = gaussian_log_prob(logits, params["log_std"], action)
        return logp, gaussian_entropy(params["log_std"], logp.shape)
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, action[..., None], -1)[..., 0]
    return logp, -(jnp.exp(logp_all) * logp_all).sum(-1)


def observe(agent: PPOState, step) -> PPOState:
    r, t = agent.rollout, agent.t
    rollout = Rollout(
        r.obs.at[t].set(step.obs), r.action.at[t].set(step.action),
        r.reward.at[t].set(step.reward), r.next_obs.at[t].set(step.next_obs),
        r.terminated.at[t].set(step.terminated), r.done.at[t].set(step.done),
    )  # fmt: skip
    return agent._replace(rollout=rollout, t=t + 1)


def gae(reward, value, next_value, terminated, done, gamma, lam):
    """GAE(lambda) over ``[N, ...]`` arrays in time order: ``delta_t = r_t + gamma (1 -
    terminated_t) V(s'_t) - V(s_t)``, ``A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}``
    with ``A_N = 0``. Returns ``(advantages, returns = A + V)``."""
    delta = reward + gamma * (1.0 - terminated) * next_value - value

    def back(a_next, x):
        d, end = x
        a = d + gamma * lam * (1.0 - end) * a_next
        return a, a

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, done), reverse=True)
    return adv, adv + value


def normalise(adv):
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def clipped_surrogate(ratio, adv, clip):
    """The clipped policy loss: the mean of ``max(-A r, -A clip(r, 1 - eps, 1 + eps))``."""
    return jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1.0 - clip, 1.0 + clip)).mean()


def value_loss(v, v_old, ret, clip, clip_vloss):
    plain = (v - ret) ** 2
    clipped = (v_old + jnp.clip(v - v_old, -clip, clip) - ret) ** 2
    return 0.5 * jnp.where(clip_vloss > 0, jnp.maximum(plain, clipped), plain).mean()


def lr_at(hp, steps):
    """The learning rate at the member's environment step ``steps``."""
    frac = jnp.clip(1.0 - steps.astype(jnp.float32) / hp["anneal_steps"], 0.0, 1.0)
    return hp["lr"] * jnp.where(hp["anneal_lr"] > 0, frac, 1.0)


def loss(static, params, batch, hp):
    obs, action, logp_old, adv, ret, v_old = batch
    logp, entropy = log_prob(static, params, obs, action)
    entropy = entropy.mean()
    log_ratio = logp - logp_old
    ratio = jnp.exp(log_ratio)
    adv = jnp.where(hp["norm_adv"] > 0, normalise(adv), adv)
    pg = clipped_surrogate(ratio, adv, hp["clip_coef"])
    v = value_of(static, params, obs)
    vl = value_loss(v, v_old, ret, hp["clip_coef"], hp["clip_vloss"])
    total = pg - hp["ent_coef"] * entropy + hp["vf_coef"] * vl
    approx_kl = ((ratio - 1.0) - log_ratio).mean()
    clipfrac = (jnp.abs(ratio - 1.0) > hp["clip_coef"]).astype(jnp.float32).mean()
    return total, jnp.stack([pg, vl, entropy, approx_kl, clipfrac])


def clip_grads(grads, max_norm):
    norm = optax.global_norm(grads)
    scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
    return jax.tree.map(lambda g: g * scale, grads)


def learn(static, agent: PPOState, key, hp):
    """GAE on the full rollout, then the epochs of minibatch updates. Returns the new
    agent (rollout emptied) and the metrics, each the mean over every minibatch."""
    r, params = agent.rollout, agent.params
    n, e = static.num_steps, static.num_envs
    value = value_of(static, params, r.obs)
    next_value = value_of(static, params, r.next_obs)
    adv, ret = gae(r.reward, value, next_value, r.terminated, r.done, hp["gamma"],
                   hp["gae_lambda"])  # fmt: skip
    logp_old, _ = log_prob(static, params, r.obs, r.action)
    flat = jax.tree.map(
        lambda x: x.reshape((n * e,) + x.shape[2:]), (r.obs, r.action, logp_old, adv, ret, value)
    )
    lr = lr_at(hp, agent.steps)
    k, size = static.num_minibatches, n * e // static.num_minibatches

    def minibatch(carry, idx):
        params, opt_state = carry
        batch = jax.tree.map(lambda x: x[idx], flat)
        (_, stats), grads = jax.value_and_grad(loss, 1, has_aux=True)(static, params, batch, hp)
        grads = clip_grads(grads, hp["max_grad_norm"])
        updates, opt_state = ADAM.update(grads, opt_state)
        params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
        return (params, opt_state), stats

    def epoch(carry, k_epoch):
        order = jax.random.permutation(k_epoch, n * e).reshape(k, size)
        return jax.lax.scan(minibatch, carry, order)

    keys = jax.random.split(key, static.update_epochs)
    (params, opt_state), stats = jax.lax.scan(epoch, (params, agent.opt_state), keys)
    means = stats.reshape(-1, len(METRICS)).mean(0)
    new = agent._replace(params=params, opt_state=opt_state, t=jnp.int32(0),
                         steps=agent.steps + n * e)  # fmt: skip
    return new, dict(zip(METRICS, means))
