"""The host engine's compiled calls of a generic algorithm (``engine.host.HostPopulation``):
the fused program's act, observe and population learn around environments stepped from
Python, with the same keys."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rlsweep.algos.base import Step
from rlsweep.algos.common import tree_select_members
from rlsweep.engine.cycle import episode_values, lane_functions, learn_population
from rlsweep.engine.programs import step_keys


@functools.cache
def host_functions(algorithm, static, lanes):
    """(act, observe_act, learn_act, cycle) of a generic algorithm for the host engine
    (``engine.host``): the fused ``StepProgram``'s act, observe and population learn, with
    the same keys. ``act`` starts a run (or a resumed one); then each step is one call of
    ``observe_act``, and a second, ``learn_act``, only where a member is due to learn;
    after two steps in a row where one was, ``cycle`` does both in one call.
    (One call that learns behind a branch costs more on a CPU: the branch copies every
    leaf of the agents that it passes through; docs/scaling.md, "The host's cycle".)
    What the host computed of a step travels as one array (``unpack``: each array
    passed costs a transfer). Observations and every ``Step`` leaf carry a lane axis,
    ``[M, E, ...]`` (``E = 1`` where the algorithm says ``num_envs`` None)."""
    act_lanes, observe_lanes = lane_functions(algorithm, static, lanes)

    def act_all(agents, obs, member_step_keys, total_steps, hp):
        def one(agent, o, sk, t, h):
            k_act, _k_env, k_learn = step_keys(sk, t)
            return act_lanes(agent, o, k_act, h), k_learn

        return jax.vmap(one)(agents, obs, member_step_keys, total_steps, hp)

    def next_act(agents, obs, act_obs, stepped, member_step_keys, total_steps, hp):
        """The actions on the next observations (``act_obs``: the reset's where an episode
        ended) of the members that stepped, and their learn keys."""
        total_steps = total_steps + stepped.astype(total_steps.dtype) * obs.shape[1]
        obs = jnp.where(stepped[:, None, None], act_obs, obs)
        return act_all(agents, obs, member_step_keys, total_steps, hp)

    def episode_info(agents, hp, *flags):
        at_end = jax.vmap(lambda a, h: episode_values(algorithm, static, a, h))(agents, hp)
        return jnp.concatenate([at_end.astype(jnp.float32), jnp.stack(flags, 1)], 1)

    def unpack(packed):
        """``HostPopulation._packed``'s one array ``[M, E, 3D + 4]``: observation, next observation,
        the observation to act on next, reward, terminated, done, valid (per member)."""
        d = (packed.shape[-1] - 4) // 3
        obs, next_obs, act_obs = (packed[..., i * d : (i + 1) * d] for i in range(3))
        reward, terminated, done, valid = (packed[..., 3 * d + i] for i in range(4))
        return obs, next_obs, act_obs, reward, terminated, done, valid[:, 0] > 0

    def observe_act(agents, packed, action, total_steps, member_step_keys, hp):
        """Observe the step, and act on the next observations as if no member learned.
        Returns the agents, ``[M, J + 1]`` float32 (episode metrics, due: one transfer),
        the actions and their learn keys. Where a member is due, ``learn_act`` follows."""
        obs, next_obs, act_obs, reward, terminated, done, valid = unpack(packed)
        step = Step(obs, action, reward, next_obs, terminated, done)
        observed = jax.vmap(observe_lanes)(agents, step, hp)
        if not algorithm.hints.freezes_itself:  # where a member is valid; a leaf kept stays kept
            observed = jax.tree.map(
                lambda new, old: old if new is old else tree_select_members(valid, new, old),
                observed,
                agents,
            )
        due = valid & jax.vmap(lambda a, h: algorithm.learn_due(static, a, h))(observed, hp)
        actions, k_next = next_act(observed, obs, act_obs, valid, member_step_keys, total_steps, hp)
        return observed, episode_info(observed, hp, due.astype(jnp.float32)), actions, k_next

    def learn_act(agents, due, k_learn, packed, total_steps, member_step_keys, hp):
        """Learn where ``due``, then act on the next observations of the members that
        stepped (a member whose update diverged is frozen). Returns the agents, ``[M, K +
        J + 2]`` float32 (learn metrics, episode metrics, learned, diverged), the actions
        and their learn keys."""
        obs, _, act_obs, _, _, _, valid = unpack(packed)
        agents, values, learned, bad = learn_population(algorithm, static, agents, k_learn, hp, due)
        stepped = valid & ~bad
        actions, k_next = next_act(agents, obs, act_obs, stepped, member_step_keys, total_steps, hp)
        info = episode_info(agents, hp, learned.astype(jnp.float32), bad.astype(jnp.float32))
        return agents, jnp.concatenate([values.astype(jnp.float32), info], 1), actions, k_next

    def cycle(agents, packed, action, total_steps, member_step_keys, hp, k_learn):
        """``observe_act`` and ``learn_act`` in one call, the learning behind a branch: for
        the steps after two where a member was due (DQN's every step), where the second
        call would cost more than the branch. Returns what ``learn_act`` does."""
        agents, info, _, _ = observe_act(agents, packed, action, total_steps, member_step_keys, hp)
        return learn_act(
            agents, info[:, -1] > 0, k_learn, packed, total_steps, member_step_keys, hp
        )

    return (
        jax.jit(act_all),
        ChangedLeaves(observe_act),
        ChangedLeaves(learn_act),
        ChangedLeaves(cycle),
    )


class ChangedLeaves:
    """``fn(agents, *rest) -> (agents, *outs)`` jitted so that only the leaves of the agents
    that ``fn`` changes cross back: those are donated and returned, the others (a leaf
    ``fn`` returns as it got it, as the parameters an observe leaves alone) are passed in
    read-only and reused. Each leaf returned from a compiled call costs microseconds on a
    CPU, more than its arithmetic in a host step (docs/scaling.md, "The host's cycle").
    Which leaves change is found by tracing ``fn`` once per agent structure."""

    def __init__(self, fn):
        self.fn, self._compiled = fn, {}

    def _split(self, agents, rest):
        leaves, treedef = jax.tree.flatten(agents)
        key = treedef  # which leaves change follows from the structure, not the shapes
        if key not in self._compiled:
            changed = []

            def probe(leaves, *rest):
                new, *_ = self.fn(treedef.unflatten(leaves), *rest)
                out = jax.tree.leaves(new)
                changed.extend(a is not b for a, b in zip(out, leaves))
                return new

            jax.eval_shape(probe, leaves, *rest)
            changed = tuple(changed)

            def split_fn(moved, kept, *rest):
                agents = treedef.unflatten(_merged(changed, moved, kept))
                new, *outs = self.fn(agents, *rest)
                return [x for x, c in zip(jax.tree.leaves(new), changed) if c], *outs

            self._compiled[key] = changed, jax.jit(split_fn, donate_argnums=(0,))
        changed, jitted = self._compiled[key]
        moved = [x for x, c in zip(leaves, changed) if c]
        kept = [x for x, c in zip(leaves, changed) if not c]
        return treedef, changed, jitted, moved, kept

    def lower(self, agents, *rest):
        _, _, jitted, moved, kept = self._split(agents, rest)
        return jitted.lower(moved, kept, *rest)

    def __call__(self, agents, *rest):
        treedef, changed, jitted, moved, kept = self._split(agents, rest)
        new, *outs = jitted(moved, kept, *rest)
        return treedef.unflatten(_merged(changed, new, kept)), *outs


def _merged(changed, moved, kept) -> list:
    """The leaves in order: from ``moved`` where ``changed``, else from ``kept``."""
    it_m, it_k = iter(moved), iter(kept)
    return [next(it_m) if c else next(it_k) for c in changed]
