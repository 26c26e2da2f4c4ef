"""The engine's CPU strategies, in one place.

XLA's CPU backend runs the small operations of an RL step one after another on one core,
runs a vmapped matrix product at about half the rate of the same products one by one, and
pays for every loop iteration it dispatches. So on a CPU the engine trains a population
differently from a GPU, with the same arithmetic per member. Each strategy is chosen here
(``engine.options.EngineOptions`` switches them for side-by-side benchmarks and tests)
and wraps an algorithm's act and learn from outside; the algorithms know none of them.

| strategy | chosen by | applied in |
|---|---|---|
| members written out one by one (act, observe, learn of an algorithm that sets ``unroll_on_cpu``, as DQN and REINFORCE) | ``unroll_members(n)``, ``one_by_one`` | ``step.StepProgram.unrolled_step`` |
| members chained: member ``i + 1`` starts once member ``i``'s outputs exist | ``one_by_one(chain=True)`` | ``StepProgram.unrolled_step`` |
| the agents carried through a chunk as a list, not a stacked array; the next action chosen right after the update (``start``) | ``loop_as_list`` | ``StepProgram.chunk`` |
| a member with no update due computes none (a real branch per member) | ``EngineOptions.skip_idle`` | ``StepProgram.unrolled_step`` |
| members of an algorithm not written out (no ``unroll_on_cpu``: PPO) learn one after another (``lax.map``) | ``learns_by_member()`` | ``step.learn_population`` |
| one program per member, each called from a thread of its own (at most ``MAX_THREADS``) | ``cpu_shards(n)`` | ``population.ShardedPopulation`` |
| forced shards (``EngineOptions.shards``) split as evenly as they go (5 -> 3 + 2), padded only for a sweep (``pad_to``) | ``shard_bounds`` | ``population.ShardedPopulation`` |
| Threefry lowered unrolled, as on a GPU | ``threefry.unrolled_threefry()`` | ``population.Population.compile`` |
| an init's independent Threefry hashes computed in one call | ``threefry.batched_on_cpu`` | ``population.Population``, ``host._init_fn`` |

Written out one by one, a member computes exactly what it computes alone, so its results
do not depend on its population (tested bit for bit). The figures behind each choice are
in docs/scaling.md, "Why the CPU code looks the way it does".
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.engine.options import current

UNROLL_MAX = 16  # members written out one by one on a CPU (compile time grows with the count)


def unroll_members(n: int | None) -> bool:
    """Whether a population of ``n`` members is written out member by member rather than
    vmapped: on a CPU, up to ``UNROLL_MAX`` members; on a GPU never, where one batched
    kernel per layer is what fills the device. ``EngineOptions.unroll`` overrides.
    ``n`` None: no limit on the count (a ``lax.map`` over members compiles one member)."""
    forced = current().unroll
    if forced is not None:
        return forced
    return jax.default_backend() == "cpu" and (n is None or n <= UNROLL_MAX)


def learns_by_member() -> bool:
    """Whether ``step.learn_population`` runs members one after another: on a CPU (no
    limit on the count: ``lax.map`` compiles one member's update whatever the population),
    not on a GPU. ``EngineOptions.unroll`` overrides, as for ``unroll_members``."""
    return unroll_members(None)


def _member(tree, i: int):
    """Member ``i`` of ``tree``: element ``i`` of a list, else row ``i`` of every leaf."""
    return tree[i] if isinstance(tree, list) else jax.tree.map(lambda x: x[i], tree)


def one_by_one(fn, n: int, *trees, chain: bool = False) -> list:
    """``[fn(i, *member i of trees) for i < n]``, written out member by member (``trees``:
    lists of per-member values or batched pytrees). ``chain``: member ``i + 1``'s inputs
    wait behind an optimisation barrier for member ``i``'s outputs (no value changes). Left
    independent, XLA's thunk executor interleaves the members over its worker threads, so
    each member's parameters, optimiser state and gradients (about 2.7 MB for DQN at
    H=256, more than a core's L2 cache) keep being evicted and fetched again; chained,
    each member runs start to finish on one core."""
    outs: list = []
    for i in range(n):
        args = tuple(_member(t, i) for t in trees)
        if chain and outs:
            _, args = jax.lax.optimization_barrier((outs[-1], args))
        outs.append(fn(i, *args))
    return outs


def loop_as_list(step, start, active, carry, hp, budget, floor):
    """``bounded_loop`` (``engine.programs``) for a program written out member by member:
    ``carry.agent`` travels through the loop as a list of the members' agents, split once
    per chunk and stacked back at its end (slicing and stacking them every step would copy
    every parameter). ``step(carry, agents, extra, hps, hp) -> (carry, agents, extra)``,
    with ``carry.agent`` None and ``hps`` the members' hyperparameters as a list.

    ``extra``: what a software-pipelined step hands to the next (a member's next action,
    chosen while its parameters are in cache): ``start(carry, agents, hps)`` at the
    chunk's start, dropped at its end."""
    n = carry.episode.shape[0]
    agents = [_member(carry.agent, i) for i in range(n)]
    hps = [_member(hp, i) for i in range(n)]
    rest = carry.replace(agent=None)
    extra = start(rest, agents, hps)

    def cond(state):
        i, c, _, _ = state
        return (i < budget) & (jnp.sum(jax.vmap(active)(c)) > floor)

    def body(state):
        i, c, a, x = state
        return (i + 1, *step(c, a, x, hps, hp))

    _, rest, agents, _ = jax.lax.while_loop(cond, body, (jnp.int32(0), rest, agents, extra))
    return rest.replace(agent=jax.tree.map(lambda *xs: jnp.stack(xs), *agents))


def cores() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def cpu_shards(members: int) -> int:
    """How many programs (shards) a population of ``members`` runs as: on a CPU one per
    member, each its own call from a thread of its own; elsewhere one program of them all.
    ``EngineOptions.shards`` overrides.

    One member per program on a CPU: every member runs the same compiled program, so
    the compile is one member's whatever the population; each call keeps one member's
    parameters, optimiser state and replay in cache for the whole chunk; and the OS
    spreads the calls over the cores, with no core waiting for a busier shard at the
    chunk's end. Measured as fast or faster, within the machine's noise, for every
    algorithm and population the benchmarks run (``benchmarks/layouts.py``;
    docs/scaling.md, "Several cores of one CPU")."""
    forced = current().shards
    if forced is not None:
        return max(1, min(forced, members))
    if jax.default_backend() != "cpu":
        return 1
    return max(1, members)


MAX_THREADS = 64  # threads that call a population's programs; more programs queue for them


def shard_bounds(n: int, shards: int, pad_to: int | None):
    """``(start, stop, pad)`` of each shard of ``n`` members. With ``pad_to`` (a sweep's
    batches of varying size) every shard is padded with phantoms to one size (``pad``) so
    that they share one compiled program; without it the members split as evenly as they
    go (5 over 2: 3 + 2; ``pad`` None), one program per distinct size, since a phantom
    can cost a full update every step. One member per shard (a CPU's default) is the
    same either way: ``n`` shards of one."""
    if pad_to:
        per = -(-max(n, pad_to) // shards)
        return [(i, min(i + per, n), per) for i in range(0, n, per)]
    sizes = [len(r) for r in np.array_split(np.arange(n), min(shards, n))]
    starts = np.cumsum([0] + sizes[:-1])
    return [(int(a), int(a) + k, None) for a, k in zip(starts, sizes)]
