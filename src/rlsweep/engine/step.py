"""The generic fused program: any ``Algorithm`` (``rlsweep.algos.base``) compiled whole.

Every member steps asynchronously (auto-reset, as DQN's program): per environment step
of the population,

1. act: ``algorithm.act`` on every member's observation (key ``k_act``);
2. step: the JAX environment (key ``k_env``); an episode ends at termination or at
   ``max_steps`` (truncation is not termination);
3. observe: ``algorithm.observe`` with the ``Step`` (frozen members keep their agent);
4. learn: behind one scalar branch, taken when any active member's ``learn_due`` holds,
   ``algorithm.learn`` vmapped over the population (key ``k_learn``); the new agent is
   kept for the members due whose update is finite, and a member whose update is not
   finite is frozen (``diverged``) with the agent it had;
5. bookkeeping: returns, lengths, the episode log, the mean of each learn metric over the
   episode's updates (NaN in an episode without one), auto-reset.

Keys: ``(k_act, k_env, k_learn) = split(fold_in(step_key, t), 3)`` at member step ``t``,
with the parameter, step and reset streams of ``programs._keys``: the host engine draws
the same keys (``engine.host``), so both engines give a member the same random stream.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rlsweep.algos.base import Step
from rlsweep.algos.common import all_finite, tree_select
from rlsweep.engine.programs import (
    EpisodeLog,
    _counters,
    _keys,
    _log_init,
    _log_write,
    bounded_loop,
    step_keys,
    tree_select_members,
)


class StepCarry(struct.PyTreeNode):
    agent: Any
    env_state: Any
    obs: jax.Array
    ep_return: jax.Array
    ep_length: jax.Array
    metric_sum: jax.Array  # [K] float32, this episode's learn metrics summed over updates
    metric_count: jax.Array  # int32: updates in this episode
    episode: jax.Array
    total_steps: jax.Array
    diverged: jax.Array
    step_key: jax.Array
    reset_key: jax.Array
    log: EpisodeLog


def learn_population(algorithm, static, agents, keys, hp, due):
    """``algorithm.learn`` for the members ``due`` (others keep their agent), behind one
    scalar branch: nothing runs on steps where no member is due. Returns the agents, the
    metrics ``[M, K]`` (in ``algorithm.metrics`` order), which members learned and which
    of those diverged (a non-finite metric or policy parameter)."""
    names = algorithm.metrics
    m = due.shape[0]

    def run(agents):
        new, metrics = jax.vmap(lambda a, k, h: algorithm.learn(static, a, k, h))(agents, keys, hp)
        values = (
            jnp.stack([metrics[n].astype(jnp.float32) for n in names], -1)
            if names
            else (jnp.zeros((m, 0), jnp.float32))
        )
        finite = jax.vmap(lambda a, v: all_finite(algorithm.policy_params(a)) & all_finite(v))(
            new, values
        )
        keep = due & finite
        return tree_select_members(keep, new, agents), values, keep, due & ~finite

    def skip(agents):
        return agents, jnp.zeros((m, len(names)), jnp.float32), due & False, due & False

    return jax.lax.cond(jnp.any(due), run, skip, agents)


class StepProgram:
    """The fused program of a generic ``Algorithm`` (the interface of ``DQNProgram``).
    Vmapped on every device (``unrolls`` False): a member's results are a draw from the
    same distribution whatever its population, not always the same draw."""

    unrolls = False
    budget_unit = "steps"

    def __init__(self, algorithm, env, static, cfg, max_steps: int):
        self.algorithm, self.env, self.static = algorithm, env, static
        self.n_episodes, self.max_steps = cfg.episodes, max_steps
        self.metric_names = tuple(algorithm.metrics)

    def hyper(self, cfg):
        return self.algorithm.hyper(cfg)

    def init(self, member_key, hp) -> StepCarry:
        k_params, k_step, k_reset = _keys(member_key)
        obs, env_state = self.env.reset(jax.random.fold_in(k_reset, 0))
        return StepCarry(
            agent=self.algorithm.init(self.static, k_params, hp),
            env_state=env_state,
            obs=obs,
            ep_return=jnp.float32(0),
            ep_length=jnp.int32(0),
            metric_sum=jnp.zeros((len(self.metric_names),), jnp.float32),
            metric_count=jnp.int32(0),
            **_counters(k_step, k_reset, _log_init(self.n_episodes, self.metric_names)),
        )

    def active(self, c: StepCarry) -> jax.Array:
        return (c.episode < self.n_episodes) & ~c.diverged

    def population_step(self, c: StepCarry, hp) -> StepCarry:
        algo, static, env = self.algorithm, self.static, self.env
        active = jax.vmap(self.active)(c)
        k_act, k_env, k_learn = jax.vmap(step_keys)(c.step_key, c.total_steps)
        action = jax.vmap(lambda a, o, k, h: algo.act(static, a, o, k, h))(
            c.agent, c.obs, k_act, hp
        )
        next_obs, env_state, reward, terminated = jax.vmap(env.step)(k_env, c.env_state, action)
        done = terminated | (c.ep_length + 1 >= self.max_steps)
        step = Step(c.obs, action, reward, next_obs, terminated.astype(jnp.float32),
                    done.astype(jnp.float32))  # fmt: skip
        observed = jax.vmap(lambda a, s, h: algo.observe(static, a, s, h))(c.agent, step, hp)
        agent = jax.vmap(tree_select)(active, observed, c.agent)
        due = active & jax.vmap(lambda a, h: algo.learn_due(static, a, h))(agent, hp)
        agent, values, learned, bad = learn_population(algo, static, agent, k_learn, hp, due)
        return jax.vmap(self._finish)(c.replace(agent=agent), active, next_obs, env_state,
                                      reward, done, values, learned, bad)  # fmt: skip

    def _finish(self, c: StepCarry, active, next_obs, env_state, reward, done, values,
                learned, bad) -> StepCarry:  # fmt: skip
        """One member's bookkeeping after its step: records, auto-reset, freezing."""
        ep_length, ep_return = c.ep_length + 1, c.ep_return + reward
        metric_sum = c.metric_sum + jnp.where(learned, values, 0.0)
        metric_count = c.metric_count + learned.astype(jnp.int32)
        total_steps = c.total_steps + 1
        record = done & active & ~bad
        mean = jnp.where(metric_count > 0, metric_sum / jnp.maximum(metric_count, 1), jnp.nan)
        log = _log_write(c.log, c.episode, record, ep_return, ep_length, total_steps,
                         dict(zip(self.metric_names, mean)))  # fmt: skip
        reset_obs, reset_state = self.env.reset(jax.random.fold_in(c.reset_key, c.episode + 1))
        new = c.replace(
            env_state=tree_select(done, reset_state, env_state),
            obs=jnp.where(done, reset_obs, next_obs),
            ep_return=jnp.where(done, 0.0, ep_return),
            ep_length=jnp.where(done, 0, ep_length),
            metric_sum=jnp.where(done, 0.0, metric_sum),
            metric_count=jnp.where(done, 0, metric_count),
            episode=c.episode + record.astype(jnp.int32),
            total_steps=total_steps,
            log=log,
        )
        out = tree_select(active & ~bad, new, c)
        return out.replace(diverged=c.diverged | bad)

    def chunk(self, carry: StepCarry, hp, budget: jax.Array, floor=0) -> StepCarry:
        """Up to ``budget`` environment steps of the population, stopping once no more than
        ``floor`` members are active (as ``DQNProgram.chunk``)."""
        return bounded_loop(self.population_step, self.active, carry, hp, budget, floor)

    def policy_params(self, carry: StepCarry):
        return self.algorithm.policy_params(carry.agent)

    def greedy(self, static):
        return lambda params, obs, hp: self.algorithm.greedy(static, params, obs, hp)


# ------------------------------------------------------------------------------------------
# The host engine's step of a generic algorithm (engine.host drives it)
# ------------------------------------------------------------------------------------------


class StepHostDriver:
    """``StepProgram``'s cycle around Gymnasium environments stepped by the host: the same
    act, observe, learn and keys; the learn metrics summed per episode in ``state.own``."""

    def init(self, pop, state) -> None:
        m, k = pop.padded_size, len(pop.program.metric_names)
        state.own = {
            "metric_sum": np.zeros((m, k), np.float64),
            "metric_count": np.zeros(m, np.int64),
        }

    def compile(self, pop, state) -> None:
        m = pop.padded_size
        valid, zeros_f = np.zeros(m, bool), np.zeros(m, np.float32)
        act, learn = _step_functions(pop.algorithm, pop.program.static)
        act_args = (state.agents, state.obs, state.step_keys, state.total_steps, pop.hp)
        pop._aot("act", act, act_args)
        _, k_learn = jax.eval_shape(act, *act_args)
        learn_args = (
            state.agents, state.obs, np.zeros(m, np.int32), zeros_f, state.obs, zeros_f,
            zeros_f, valid, k_learn, pop.hp,
        )  # fmt: skip
        pop._aot("learn", learn, learn_args)

    def step(self, pop, state) -> None:
        """One step of every active member of a generic algorithm: act, step the
        environments, observe and (where due) learn: ``StepProgram``'s cycle."""
        act, learn = _step_functions(pop.algorithm, pop.program.static)
        active = pop._active(state)
        actions_dev, k_learn = act(
            state.agents, state.obs, state.step_keys, state.total_steps, pop.hp
        )
        actions = np.asarray(actions_dev)
        next_obs, reward, terminated, ended = pop._step_envs(state, actions, active)
        state.agents, values, learned, bad = learn(
            state.agents, state.obs, actions_dev, reward, next_obs, terminated,
            ended.astype(np.float32), active, k_learn, pop.hp,
        )  # fmt: skip
        values, learned, bad = (np.asarray(x) for x in jax.device_get((values, learned, bad)))
        state.steps += 1
        state.diverged |= bad
        stepped = active & ~bad  # a member whose update diverged is frozen as it was
        state.own["metric_sum"] += np.where(learned[:, None], values, 0.0)
        state.own["metric_count"] += learned
        state.total_steps += stepped
        state.ep_length += stepped
        state.ep_return += np.where(stepped, reward, 0.0)
        state.obs = np.where(stepped[:, None], next_obs, state.obs)
        for i in np.flatnonzero(stepped & ended):
            e = state.episode[i]
            pop._log(state, i, e)
            n = state.own["metric_count"][i]
            for k, name in enumerate(pop.program.metric_names):
                state.log_metrics[name][i, e] = state.own["metric_sum"][i, k] / n if n else np.nan
            state.episode[i] += 1
            state.ep_length[i] = 0
            state.ep_return[i] = 0.0
            state.own["metric_sum"][i] = 0.0
            state.own["metric_count"][i] = 0
            if state.episode[i] < pop.n_episodes:
                pop._reset(state, i)


@functools.cache
def _step_functions(algorithm, static):
    """(act, learn) of a generic algorithm: the fused ``StepProgram``'s act, and its
    observe and population learn, with the same keys."""

    def act_all(agents, obs, member_step_keys, total_steps, hp):
        def one(agent, o, sk, t, h):
            k_act, _k_env, k_learn = step_keys(sk, t)
            return algorithm.act(static, agent, o, k_act, h), k_learn

        return jax.vmap(one)(agents, obs, member_step_keys, total_steps, hp)

    def learn_all(agents, obs, action, reward, next_obs, terminated, done, valid, k_learn, hp):
        step = Step(obs, action, reward, next_obs, terminated, done)
        observed = jax.vmap(lambda a, s, h: algorithm.observe(static, a, s, h))(agents, step, hp)
        agents = jax.vmap(tree_select)(valid, observed, agents)
        due = valid & jax.vmap(lambda a, h: algorithm.learn_due(static, a, h))(agents, hp)
        return learn_population(algorithm, static, agents, k_learn, hp, due)

    return jax.jit(act_all), jax.jit(learn_all, donate_argnums=(0,))
