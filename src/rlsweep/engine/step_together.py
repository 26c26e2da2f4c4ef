"""The fused step program's path for an algorithm that ``learns_together`` where its
members' learning is vmapped (``EngineHints.learns_together``): members step in rounds
until every active one is due, then learn in one batched update, logged with the episodes
that ended on the step each fell due (a mixin of ``engine.step.StepProgram``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rlsweep.engine.cpu import learns_by_member, unroll_members
from rlsweep.engine.cycle import episode_values, learn_population
from rlsweep.engine.programs import EpisodeLog, StepCarry, step_keys


class LearnTogether:
    """``StepProgram``'s rounds of stepping and one batched update."""

    def waits(self, m: int) -> bool:
        """Whether the members of a program of ``m`` slots learn together
        (``EngineHints.learns_together``): where their learning is vmapped."""
        algo = self.algorithm
        if not algo.hints.learns_together:
            return False
        return not (unroll_members(m) if algo.hints.unroll_on_cpu else learns_by_member())

    def _chunk_together(self, carry: StepCarry, hp, budget, floor) -> StepCarry:
        """``chunk`` for members that learn together, in rounds: the members step until
        every active one waits to learn (``population_step(together=True)``), then they
        learn in one batch (``_learn_together``). ``budget`` counts steps; a chunk ends
        between rounds, with no member waiting (there members can be moved between
        programs, saved or stopped). No branch over the agents per step: on a CPU a
        branch copies what it passes through."""

        def stepping(state):
            _, c = state
            return jnp.any(jax.vmap(self.active)(c) & ~self._due(c, hp))

        def step(state):
            i, c = state
            return i + 1, self.population_step(c, hp, together=True)

        def round_(state):
            i, c = jax.lax.while_loop(stepping, step, state)
            # a round counts one step at least (a ``learn`` that left ``learn_due`` true,
            # against the contract, would otherwise never end the chunk)
            return jnp.maximum(i, state[0] + 1), self._learn_together(c, hp)

        def more(state):
            i, c = state
            return (i < budget) & (jnp.sum(jax.vmap(self.active)(c)) > floor)

        return jax.lax.while_loop(more, round_, (jnp.int32(0), carry))[1]

    def _learn_together(self, c: StepCarry, hp) -> StepCarry:
        """The update of the waiting members: one batched ``learn_population`` on the
        learn keys of the step each fell due on (its last). Each update's metrics (and
        ``at_episode_end``'s, of the agent it leaves) go to the log rows of the episodes
        that ended on that step, as if it had run there; a member whose update diverged is
        frozen with the agent it had, and those episodes are taken out of its log again,
        as a step whose update diverges records none."""
        algo, static = self.algorithm, self.static
        pending = self._due(c, hp)
        k_learn = jax.vmap(step_keys)(c.step_key, c.total_steps - self.n_lanes)[2]
        agent, values, learned, bad = learn_population(algo, static, c.agent, k_learn, hp, pending)
        at_end = jax.vmap(lambda a, h: episode_values(algo, static, a, h))(agent, hp)
        rows = jax.vmap(self._rows)(c)
        out = jax.vmap(self._learned)(c.replace(agent=agent), rows, values, learned, bad, at_end)
        # the probe's ``before``: the episode count of the members that learned as it was
        # before the episodes of the step they fell due on
        n = jnp.sum(rows < self.capacity, axis=1).astype(c.episode.dtype)
        before = out.replace(episode=out.episode - jnp.where(learned, n, 0))
        return self._probe_if(jnp.any(learned), before, out, agent, hp)

    def _rows(self, c: StepCarry) -> jax.Array:
        """``[E]`` the log rows of the episodes that ended on a member's last step (the
        log's capacity where none): the last ``E`` rows whose end step is its step count."""
        rows = c.episode - self.n_lanes + jnp.arange(self.n_lanes)
        ok = (rows >= 0) & (c.log.end_step[jnp.maximum(rows, 0)] == c.total_steps)
        return jnp.where(ok & (c.total_steps > 0), rows, self.capacity)

    def _learned(self, c: StepCarry, rows, values, learned, bad, at_end) -> StepCarry:
        """One member's bookkeeping after an update it waited for (``_learn_together``;
        ``rows``: ``_rows``)."""
        recorded = rows < self.capacity
        ended = jnp.any(recorded)
        s = c.metric_sum + jnp.where(learned, values, 0.0)
        count = c.metric_count + learned.astype(jnp.int32)
        mean = jnp.where(count > 0, s / jnp.maximum(count, 1), jnp.nan)
        mean = jnp.concatenate([mean, at_end])
        write = jnp.where(learned & recorded, rows, self.capacity)
        log = c.log
        metrics = dict(log.metrics)
        for j, name in enumerate(self.metric_names):
            metrics[name] = metrics[name].at[write].set(mean[j], mode="drop")
        clear = jnp.where(bad & recorded, rows, self.capacity)  # back to ``_log_init``'s
        log = EpisodeLog(
            log.ret.at[clear].set(0.0, mode="drop"),
            log.length.at[clear].set(0, mode="drop"),
            log.end_step.at[clear].set(0, mode="drop"),
            {
                k: v.at[clear].set(jnp.nan if k in self.probe_names else 0.0, mode="drop")
                for k, v in metrics.items()
            },
        )
        reset = learned & ended
        return c.replace(
            metric_sum=jnp.where(reset, 0.0, s),
            metric_count=jnp.where(reset, 0, count),
            episode=c.episode - jnp.where(bad, jnp.sum(recorded), 0).astype(c.episode.dtype),
            total_steps=c.total_steps - jnp.where(bad, self.n_lanes, 0),
            diverged=c.diverged | bad,
            log=log,
        )
