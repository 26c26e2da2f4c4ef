"""The engine lowers Threefry unrolled on a CPU (``rlsweep.engine.cpu.threefry``): same
numbers as JAX's rolled loop, no loop left in the program, JAX's rule back afterwards."""

import dataclasses
import re

import jax
import numpy as np
import pytest
from helpers import finish_compiles_ahead

from rlsweep import make_config
from rlsweep.engine import population as P
from rlsweep.engine.cpu import threefry as lowering
from rlsweep.engine.cpu.threefry_batch import equations


def _split_is_rolled() -> bool:
    text = jax.jit(lambda k: jax.random.split(k, 3)).lower(jax.random.PRNGKey(0)).as_text()
    return "stablehlo.while" in text


def _threefry_loops(pop) -> int:
    text = pop._chunk.as_text()
    return len(
        [
            line
            for line in text.splitlines()
            if re.search(r"= .* while\(", line) and "threefry" in line
        ]
    )


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU lowering only")
def test_the_rule_is_swapped_only_inside_the_block_and_nests():
    finish_compiles_ahead()
    assert lowering.available()
    assert _split_is_rolled()  # JAX's own CPU rule
    with lowering.unrolled_threefry():
        assert not _split_is_rolled()
        with lowering.unrolled_threefry():  # a second shard lowering at the same time
            assert not _split_is_rolled()
        assert not _split_is_rolled()
    assert _split_is_rolled()


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU lowering only")
@pytest.mark.parametrize(
    "algo",
    ["dqn", pytest.param("reinforce", marks=pytest.mark.slow)],  # one rule, both
)
def test_unrolled_program_has_no_threefry_loop_and_the_same_numbers(algo, engine):
    kw = dict(hidden_dim=16, batch_size=8) if algo == "dqn" else dict(hidden_dim=16)
    cfg = make_config(algo, episodes=40, eval_episodes=0, **kw)
    budget = 300  # environment steps: both train on the generic cycle on a CPU
    carries, loops = [], []
    for rolled in ("1", "0"):
        engine(unrolled_threefry=rolled == "0")
        P._PROGRAMS.clear()  # compile afresh under each lowering
        pop = P.Population([cfg], [0])  # the suite's most shared DQN shape, unrolled
        carry = pop.advance(pop.init(), budget)
        loops.append(_threefry_loops(pop))
        carries.append(jax.tree.map(np.asarray, carry))
    P._PROGRAMS.clear()
    assert loops[0] > 0 and loops[1] == 0
    assert int(carries[0].total_steps.min()) > 100  # it really ran
    for a, b in zip(jax.tree.leaves(carries[0]), jax.tree.leaves(carries[1])):
        np.testing.assert_array_equal(a, b)


def _draws(jaxpr) -> list[tuple]:
    """``(primitive, shape)`` of every Threefry hash and every draw of random bits in
    ``jaxpr`` and the jaxprs nested in it."""
    return [
        (e.primitive.name, e.outvars[0].aval.shape)
        for e in equations(jaxpr)
        if e.primitive.name in ("threefry2x32", "random_bits")
    ]


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU lowering only")
@pytest.mark.parametrize("unrolled", [True, False])
def test_a_written_out_members_minibatch_draws_are_hashed_in_one_call(unrolled, engine):
    """DQN's minibatch indices (``randint``: a key split, then two draws of ``batch_size``
    bits) are hashed in one call in the written-out chunk program where the engine lowers
    Threefry unrolled (``4 * batch_size``: the two draws' counters, hashed twice so that
    both of the hash's output words come from one kernel), and are JAX's two draws where it
    does not (``EngineOptions(unrolled_threefry=False)``). Bit for bit the same numbers:
    ``test_unrolled_program_has_no_threefry_loop_and_the_same_numbers``."""
    engine(unrolled_threefry=unrolled)
    cfg = make_config("dqn", episodes=40, eval_episodes=0, hidden_dim=16, batch_size=8)
    pop = P.Population([cfg], [0])
    carry = pop.init(compile_chunk=False)
    with lowering.unrolled_threefry():
        closed = jax.make_jaxpr(pop.program.chunk)(carry, pop.hp, 1, 0)
    draws = _draws(closed.jaxpr)
    assert (("threefry2x32", (32,)) in draws) == unrolled
    assert draws.count(("random_bits", (8,))) == (0 if unrolled else 2)


def test_the_chunk_program_compiles_beside_the_init():
    """``Population.init`` starts the chunk program's compile from the init's shapes, in a
    thread of its own: once it is done the program is there without ``compile`` having
    been called, and the run advances with it (the shapes lowered are the carry's).
    ``init(compile_chunk=False)`` starts none."""
    cfg = make_config("dqn", episodes=5, eval_episodes=0, hidden_dim=24, batch_size=8)
    P._PROGRAMS.clear()
    look = P.Population([cfg], [0])  # an initial state only: no compile starts
    look.init(compile_chunk=False)
    assert look._cache_key not in P._AHEAD and look._chunk is None
    pop = P.Population([cfg], [0])
    carry = pop.init()
    P._AHEAD[pop._cache_key].result()
    assert pop._chunk is not None and pop._cache_key in P._PROGRAMS
    chunk = pop._chunk
    carry = pop.advance(carry, 200)
    assert pop._chunk is chunk and pop._cache_key not in P._AHEAD
    assert int(np.asarray(carry.total_steps).min()) > 0  # it ran
    P._PROGRAMS.clear()


def test_a_population_of_another_size_is_made_without_a_compile():
    """A population's inputs (the members' stacked hyperparameters, their keys, the phantom
    flags and the budget) are NumPy arrays placed on the device, the keys from one compiled
    call per seed: once one population is made, one of another member count, padded, with
    other seeds, compiles nothing before its init. Its keys are ``member_key``'s."""
    import threading

    cfg = make_config("reinforce", episodes=5, eval_episodes=0, hidden_dim=8)
    P.Population([cfg], [0])
    finish_compiles_ahead()
    compiles, me = [], threading.get_ident()

    def listen(event, duration, **kwargs):  # this thread's compiles, not a background one's
        if event == "/jax/core/compile/backend_compile_duration" and threading.get_ident() == me:
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        pop = P.Population([cfg] * 3, [4, 5, 6], pad_to=4)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiles == []
    assert pop.padded_size == 4 and pop.hp["lr_policy"].shape == (4,)
    keys = np.stack([np.asarray(P.member_key(s)) for s in (4, 5, 6, 6)])
    np.testing.assert_array_equal(np.asarray(pop.keys), keys)
    assert np.asarray(pop._phantom).tolist() == [False, False, False, True]


def test_a_prepared_program_is_there_when_its_population_is_made():
    """``experiment.prepare`` compiles the programs of a later ``train_together`` in a
    thread of its own: a population of those shapes made afterwards holds its compiled
    chunk program from the start, and trains what an unprepared one trains; a
    configuration the real call refuses leaves its error in the future."""
    from rlsweep import experiment

    cfg = make_config("dqn", episodes=4, eval_episodes=0, hidden_dim=16, batch_size=8, seeds=2)
    P._PROGRAMS.clear()
    unprepared = experiment.train_together([cfg], evaluate=False)
    P._PROGRAMS.clear()
    experiment.prepare([cfg]).result()
    pop = P.make_population([cfg, cfg], [cfg.seed, cfg.seed + 1])
    assert all(p._chunk is not None for p in pop.parts)
    prepared = experiment.train_together([cfg], evaluate=False)
    P._PROGRAMS.clear()
    for a, b in zip(unprepared, prepared, strict=True):
        np.testing.assert_array_equal(a.returns, b.returns)
        np.testing.assert_array_equal(a.lengths, b.lengths)
    bad = experiment.prepare([dataclasses.replace(cfg, lr=-1.0)]).exception()
    assert bad is not None and "lr=-1.0" in str(bad)


def test_budgets_of_one_log_capacity_share_one_program_and_a_shorter_run_is_its_prefix():
    """The episode budget is a number in each member's carry, not a shape: a run of 12
    episodes trains the program a run of 40 compiled (both logs hold 64 rows) and learns
    what the 40-episode run learned in its first 12 episodes, bit for bit. A budget past
    the capacity is a program of its own."""
    # test_checkpoint.py's learner: its programs are in the compile cache already
    cfg = make_config(
        "dqn", hidden_dim=32, batch_size=16, buffer_size=2000, episodes=40, eval_episodes=0,
        lr=3e-3, epsilon_decay=0.9, target_update=10, seeds=2,
    )  # fmt: skip
    P._PROGRAMS.clear()
    long = P.make_population([cfg] * 2, [0, 1]).run()
    pop = P.make_population([cfg.replace(episodes=12)] * 2, [0, 1])
    assert all(p._chunk is not None for p in pop.parts)  # compiled by the 40-episode run
    short = pop.run()
    assert short.returns.shape == (2, 12) and long.returns.shape == (2, 40)
    for name in ("returns", "lengths", "end_steps"):
        np.testing.assert_array_equal(getattr(short, name), getattr(long, name)[:, :12])
    for k, v in short.metrics.items():
        np.testing.assert_array_equal(v, long.metrics[k][:, :12])
    np.testing.assert_array_equal(short.total_steps, long.end_steps[:, 11])
    assert (short.total_steps < long.total_steps).all()
    past = P.make_population([cfg.replace(episodes=65)] * 2, [0, 1])
    assert all(p._chunk is None for p in past.parts)
    P._PROGRAMS.clear()
