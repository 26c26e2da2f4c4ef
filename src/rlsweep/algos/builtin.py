"""The built-in agents' registry entries: what the CLI, configs, tune, the policy loader
and the report need of Dueling DQN and REINFORCE.

Kept apart from their maths (``algos/dqn.py``, ``algos/reinforce.py``) so that the
registry, and with it ``rlsweep --help``, loads without JAX: each method imports its
agent's module when it is first called. Every agent trains through the generic cycle in
both engines (``engine.step``, ``engine.host``).
"""

from __future__ import annotations

from rlsweep.algos.base import Algorithm, EngineHints, Param, register
from rlsweep.config import DQNConfig, PPOConfig, ReinforceConfig, SACConfig


def _dqn():
    from rlsweep.algos import dqn  # JAX loads at the first program, not at `rlsweep --help`

    return dqn


def _reinforce():
    from rlsweep.algos import reinforce  # as _dqn

    return reinforce


def _ppo():
    from rlsweep.algos import ppo  # as _dqn

    return ppo


def _sac():
    from rlsweep.algos import sac  # as _dqn

    return sac


class DQN(Algorithm):
    """Dueling DQN (docs/algorithms.md), mean (Type-1) or max (Type-2) aggregation, plain or
    Double DQN's target."""

    name = "dqn"
    config = DQNConfig
    metrics = ("losses/td_loss",)
    episode_metrics = ("charts/epsilon",)
    space = (  # the seed study's
        Param("batch_size", choices=(32, 64, 128)),
        Param("epsilon_decay", 0.98, 0.999),
        Param("hidden_dim", choices=(64, 128, 256, 512)),
        Param("lr", 1e-5, 1e-2, log=True),
        Param("target_update", choices=(10, 50, 100)),
    )
    # unrolled: StepProgram.unrolled_step; it freezes itself: observe only stores, and an
    # update not finite is not applied
    hints = EngineHints(unroll_on_cpu=True, freezes_itself=True)

    def run_name(self, cfg):
        return f"dqn-{cfg.aggregation}"

    # The contract's functions (an ``dqn.Agent`` per member), for the generic engines.
    def init(self, static, key, hp):
        return _dqn().agent_init(static, key, hp)

    def act(self, static, agent, obs, key, hp):
        return _dqn().act(static, agent.dqn, obs, key, hp)

    def observe(self, static, agent, step, hp):
        return _dqn().observe(agent, step)

    def learn_due(self, static, agent, hp):
        return _dqn().learn_due(static, agent, hp)

    def learn(self, static, agent, key, hp):
        return _dqn().learn(static, agent, key, hp)

    def learn_vmapped(self, static, agents, keys, hp, due):
        return _dqn().learn_population(static, agents, keys, hp, due)

    def at_episode_end(self, static, agent, hp):
        return {"charts/epsilon": agent.dqn.epsilon}

    def greedy(self, static, params, obs, hp):
        return _dqn().greedy_action(static, params, obs, hp["aggregation"])

    def policy_params(self, agent):
        return agent.dqn.params


class Reinforce(Algorithm):
    """Monte-Carlo REINFORCE, without or with the TD(0)-trained value baseline."""

    name = "reinforce"
    config = ReinforceConfig
    metrics = (  # with the baseline (``learn_metrics``: without it, no value loss, no v_start)
        "losses/policy_loss", "losses/value_loss", "diagnostics/adv_mean",
        "diagnostics/adv_std", "diagnostics/entropy", "diagnostics/grad_norm",
        "diagnostics/v_start",
    )  # fmt: skip
    space = (  # the seed study's
        Param("hidden_dim", choices=(64, 128, 256, 512)),
        Param("lr_policy", 1e-4, 1e-2, log=True),
        Param("lr_value", 1e-4, 1e-2, log=True),  # dropped without a baseline
    )
    # vmapped, one batched update per round of episodes, not the whole population's update
    # whenever any member's episode ends (docs/scaling.md, "REINFORCE on the generic cycle");
    # its TD(0) step and trajectory row take the mask
    hints = EngineHints(unroll_on_cpu=True, learns_together=True, masks_observe=True)

    def search_space(self, cfg):
        space = super().search_space(cfg)
        return [p for p in space if cfg.baseline == "td0" or p.name != "lr_value"]

    def run_name(self, cfg):
        return f"reinforce-{cfg.baseline}"

    # The contract's functions, over a ``reinforce.Agent`` per member.
    def init(self, static, key, hp):
        return _reinforce().agent_init(static, key)

    def act(self, static, agent, obs, key, hp):
        return _reinforce().act(static, agent.learner, obs, key)

    def observe(self, static, agent, step, hp):
        return _reinforce().observe(static, agent, step, hp)

    def learn_due(self, static, agent, hp):
        return agent.ended

    def learn(self, static, agent, key, hp):
        return _reinforce().learn(static, agent, hp)

    def learn_vmapped(self, static, agents, keys, hp, due):
        return _reinforce().learn_population(static, agents, hp, due)

    def learn_metrics(self, static):
        return _reinforce().learn_metrics(static)

    def probe_plan(self, static):
        every = static.grad_var_every if _reinforce().has_baseline(static) else 0
        names = _reinforce().GRAD_VAR_METRICS if every else ()
        return names, every, static.grad_var_episodes

    def probe(self, static, agent, rollouts, hp):
        return _reinforce().gradient_variances(
            static, agent.learner, _reinforce().Trajectory(*rollouts), hp["gamma"]
        )

    def greedy(self, static, params, obs, hp):
        return _reinforce().greedy_action(static, params, obs)

    def policy_params(self, agent):
        return agent.learner.policy_params


class PPO(Algorithm):
    """PPO, clipped surrogate, discrete or continuous (Gaussian) actions, on the generic
    step program: rollouts of ``num_steps`` over ``num_envs`` lanes per member, learned
    from when full."""

    name = "ppo"
    config = PPOConfig
    action_spaces = ("discrete", "continuous")
    metrics = (
        "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
        "losses/clipfrac",
    )  # fmt: skip
    space = (  # around rl-baselines3-zoo's CartPole-v1 and Acrobot-v1 settings
        Param("lr", 1e-4, 3e-3, log=True),
        Param("gamma", 0.95, 0.999),
        Param("gae_lambda", 0.8, 0.99),
        Param("clip_coef", 0.1, 0.3),
        Param("ent_coef", 1e-8, 0.05, log=True),
        Param("update_epochs", choices=(4, 10, 20)),
        Param("num_steps", choices=(32, 64, 128, 256)),
    )

    def num_envs(self, cfg):
        return cfg.num_envs

    def init(self, static, key, hp):
        return _ppo().init(static, key, hp)

    def act(self, static, agent, obs, key, hp):
        return _ppo().act(static, agent, obs, key)

    def observe(self, static, agent, step, hp):
        return _ppo().observe(agent, step)

    def learn_due(self, static, agent, hp):
        return agent.t >= static.num_steps

    def learn(self, static, agent, key, hp):
        return _ppo().learn(static, agent, key, hp)

    def greedy(self, static, params, obs, hp):
        return _ppo().greedy(static, params, obs)


class SAC(Algorithm):
    """Soft Actor-Critic, continuous actions only (``algos/sac.py``): a replay buffer per
    member, one update per environment step from ``learning_starts`` on."""

    name = "sac"
    config = SACConfig
    metrics = ("losses/q_loss", "losses/actor_loss", "losses/alpha", "losses/q_mean")
    action_spaces = ("continuous",)
    space = (
        Param("lr_q", 1e-4, 3e-3, log=True),
        Param("lr_policy", 1e-4, 1e-3, log=True),
        Param("gamma", 0.95, 0.999),
        Param("tau", 0.001, 0.02, log=True),
        Param("batch_size", choices=(64, 128, 256)),
    )

    def init(self, static, key, hp):
        return _sac().init(static, key, hp)

    def act(self, static, agent, obs, key, hp):
        return _sac().act(static, agent, obs, key, hp)

    def observe(self, static, agent, step, hp):
        return _sac().observe(agent, step)

    def learn_due(self, static, agent, hp):
        return agent.steps >= hp["learning_starts"]

    def learn(self, static, agent, key, hp):
        return _sac().learn(static, agent, key, hp)

    def greedy(self, static, params, obs, hp):
        return _sac().greedy(static, params, obs)


register(DQN())
register(Reinforce())
register(PPO())
register(SAC())
