"""The cycle's per-member pieces that every path of both engines shares: a population's
``learn`` with its divergence check (``learn_population``, ``learn_member``), the
per-episode metrics of an agent (``episode_values``), and one member's act and observe
over its environment copies (``lane_functions``, ``lane_keys``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rlsweep.algos.common import all_finite, tree_select, tree_select_members
from rlsweep.engine.cpu import learns_by_member


def learn_population(algorithm, static, agents, keys, hp, due, by_member=None):
    """``algorithm.learn`` for the members ``due`` (others keep their agent). Returns the
    agents, the metrics ``[M, K]`` (in ``algorithm.learn_metrics`` order), which members learned
    and which of those diverged (a non-finite metric or policy parameter).

    ``by_member`` (default: on a CPU, for an algorithm that does not set
    ``unroll_on_cpu``): one member after another (``lax.map``), each behind its own branch,
    so a member's update is the same computation in any population (bit for bit: a seed's
    results do not depend on its population) and a member not due (or finished) costs
    nothing. Otherwise (GPUs; an ``unroll_on_cpu`` algorithm where it is not written out,
    as past ``UNROLL_MAX`` members or on the host, whose agents stay stacked: a map would
    slice each member's whole agent, its replay buffer, every step): vmapped, one batched
    update behind ONE branch taken when any member is due, which is what fills a GPU."""
    names = algorithm.learn_metrics(static)
    m = due.shape[0]
    if by_member is None:
        by_member = learns_by_member() and not algorithm.hints.unroll_on_cpu

    def checked(new, metrics):
        values = _stacked(metrics, names)
        return new, values, _finite(algorithm, new, values)

    if by_member:

        def one(x):
            agent, key, h, d = x

            def run(agent):
                new, values, finite = learn_member(algorithm, static, agent, key, h)
                return new, values, finite, ~finite

            def skip(agent):
                return agent, jnp.zeros((len(names),), jnp.float32), False, False

            return jax.lax.cond(d, run, skip, agent)

        def run_members(agents):
            return jax.lax.map(one, (agents, keys, hp, due))

    else:

        def run_members(agents):
            new, values, finite = jax.vmap(checked)(
                *algorithm.learn_vmapped(static, agents, keys, hp, due)
            )
            keep = due & finite
            if not algorithm.hints.freezes_itself:
                new = tree_select_members(finite, new, agents)
            return new, values, keep, due & ~finite

    def skip(agents):
        return agents, jnp.zeros((m, len(names)), jnp.float32), due & False, due & False

    return jax.lax.cond(jnp.any(due), run_members, skip, agents)


def learn_member(algorithm, static, agent, key, h):
    """One member's ``learn``: ``(agent, metrics [K], finite)``. A member whose update is
    not finite keeps the agent it had (an algorithm that ``freezes_itself`` sees to that
    in ``learn``)."""
    new, metrics = algorithm.learn(static, agent, key, h)
    values = _stacked(metrics, algorithm.learn_metrics(static))
    finite = _finite(algorithm, new, values)
    return (
        (new if algorithm.hints.freezes_itself else tree_select(finite, new, agent)),
        values,
        finite,
    )


def _finite(algorithm, agent, values) -> jax.Array:
    """Whether an update is finite: its metrics, and its policy parameters unless the
    algorithm ``freezes_itself`` (then its metrics say so, and checking the parameters
    would be one more pass over them per update)."""
    if algorithm.hints.freezes_itself:
        return all_finite(values)
    return all_finite(algorithm.policy_params(agent)) & all_finite(values)


def _stacked(metrics: dict, names) -> jax.Array:
    """``metrics``' scalars ``[K]`` as float32, in the order of ``names``."""
    if not names:
        return jnp.zeros((0,), jnp.float32)
    return jnp.stack([jnp.asarray(metrics[n], jnp.float32) for n in names])


def episode_values(algorithm, static, agent, hp) -> jax.Array:
    """``at_episode_end``'s metrics ``[K]`` (in ``algorithm.episode_metrics`` order)."""
    return _stacked(algorithm.at_episode_end(static, agent, hp), algorithm.episode_metrics)


def lane_functions(algorithm, static, lanes: int | None):
    """``(act, observe)`` of one member over its lanes: ``obs [E, obs_dim] -> actions
    [E]`` and a ``Step`` of ``[E, ...]`` leaves. An algorithm of one environment per member
    (``lanes`` None) sees its single lane without the axis."""
    if lanes is not None:
        return (
            lambda a, o, k, h: algorithm.act(static, a, o, k, h),
            lambda a, s, h: algorithm.observe(static, a, s, h),
        )
    return (
        lambda a, o, k, h: algorithm.act(static, a, o[0], k, h)[None],
        lambda a, s, h: algorithm.observe(static, a, jax.tree.map(lambda x: x[0], s), h),
    )


def lane_keys(key, lanes: int | None):
    """The environment-step keys of a member's lanes (one lane: the key itself)."""
    return key[None] if lanes is None else jax.random.split(key, lanes)
