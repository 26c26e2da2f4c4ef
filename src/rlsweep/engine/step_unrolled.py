"""The fused step program's CPU path for an algorithm that is written out member by
member (``EngineHints.unroll_on_cpu``, up to ``cpu.UNROLL_MAX`` members per shard): the
agents as a list, each member's observe, learn and next action on its own (a mixin of
``engine.step.StepProgram``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rlsweep.algos.common import tree_select
from rlsweep.engine.cpu import one_by_one
from rlsweep.engine.cpu.threefry import batched_on_cpu
from rlsweep.engine.cycle import episode_values, learn_member
from rlsweep.engine.options import current as current_options
from rlsweep.engine.programs import StepCarry, step_keys


class UnrolledSteps:
    """``StepProgram``'s member-by-member step (``cpu.loop_as_list`` drives it)."""

    def unrolled_step(self, c: StepCarry, agents: list, action, hps: list, hp):
        """``population_step`` with the agents as a list, one per member (``c.agent`` is
        None; ``cpu.loop_as_list``), each member's observe, learn and next action written
        out on its own (``cpu.one_by_one``), member ``i + 1``'s chained behind member
        ``i``'s. ``action [M, E]``: this step's actions, chosen at the end of the previous
        step (``first_actions`` at a chunk's start). Same values as the vmapped step
        (DQN: returns bit for bit, parameters to float32 rounding, tests/test_seeds.py) and
        as the plain act-step-observe-learn loop (tests/test_dqn.py).

        On a CPU this is what makes the generic cycle as fast as a tuned program:

        - no member's agent (a replay buffer, say) is sliced out of a stacked array or
          stacked back every step;
        - a frozen member's observe and a member's learn are real branches: a member not
          due costs nothing, and observe writes into the agent in place;
        - each member runs start to finish on one core with its parameters in cache;
        - acting is software-pipelined: a member's next action (a forward pass that reads
          every parameter for a few thousand FLOPs) is chosen right after its update,
          while the new parameters are still in cache. It is the action the next step
          would choose: the same agent, observation (after any reset) and key."""
        algo, static = self.algorithm, self.static
        n, names = len(agents), self.learn_names
        active = jax.vmap(self.active)(c)
        _, k_env, k_learn = jax.vmap(step_keys)(c.step_key, c.total_steps)
        next_obs, env_state, reward, done, step = self._env_step(c, action, k_env)
        resets = jax.lax.cond(  # an episode's reset only where one ends
            jnp.any(done), lambda: jax.vmap(self._resets)(c, done), lambda: (next_obs, env_state)
        )
        obs_after = jnp.where(done[..., None], resets[0], next_obs)
        k_next = jax.vmap(step_keys)(c.step_key, c.total_steps + self.n_lanes)[0]
        # the update's independent random draws hashed together, each group computed once
        # (DQN's minibatch indices: XLA fuses the key split and both draws of ``randint``
        # into one kernel otherwise, the chunk program's slowest to compile; the same
        # values, docs/benchmarks.md, "Where a chunk program's compile goes")
        learn = batched_on_cpu(lambda a, k, h: learn_member(algo, static, a, k, h))

        def member(i, agent, h):
            s = jax.tree.map(lambda x: x[i], step)
            if algo.hints.freezes_itself:
                agent = self._observe(agent, s, h)
            else:
                agent = jax.lax.cond(
                    active[i], lambda a: self._observe(a, s, h), lambda a: a, agent
                )
            due = active[i] & algo.learn_due(static, agent, h)

            def run(agent):
                new, values, finite = learn(agent, k_learn[i], h)
                return new, values, finite, ~finite

            def skip(agent):
                return agent, jnp.zeros((len(names),), jnp.float32), False, False

            if current_options().skip_idle:
                agent, values, learned, bad = jax.lax.cond(due, run, skip, agent)
            else:  # every slot's update computed, kept where due: the tests' reference
                # in a branch taken every step (a traced True), as the skipping path's,
                # so XLA fuses and rounds the update alike: the same values bit for bit
                new, values, finite, _ = jax.lax.cond(due | ~due, run, skip, agent)
                agent = tree_select(due, new, agent)
                learned, bad = due & finite, due & ~finite
            # the next action, right after the update (its parameters still in cache); a
            # frozen member keeps the one it has
            nxt = jax.lax.cond(
                active[i],
                lambda a: self._act(a, obs_after[i], k_next[i], h),
                lambda a: action[i],
                agent,
            )
            return agent, values, learned, bad, episode_values(algo, static, agent, h), nxt

        outs = one_by_one(member, n, agents, hps, chain=True)
        new = [o[0] for o in outs]
        values, learned, bad, at_end, nxt = (jnp.stack(x) for x in list(zip(*outs))[1:])
        out = self._finish_all(c, active, next_obs, env_state, reward, done, values,
                               learned, bad, at_end, resets)  # fmt: skip
        return self._probe_if_ended(c, out, done, new, hps), new, nxt

    def first_actions(self, c: StepCarry, agents: list, hps: list):
        """The actions of a chunk's first step, member by member (``unrolled_step``)."""
        k_act = jax.vmap(step_keys)(c.step_key, c.total_steps)[0]
        act = lambda i, a, h: self._act(a, c.obs[i], k_act[i], h)  # noqa: E731
        return jnp.stack(one_by_one(act, len(agents), agents, hps))
