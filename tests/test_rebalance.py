"""Finished members cost nothing: shards rebalance as members finish, and a member's
results do not change when it moves."""

import numpy as np
import pytest
from helpers import leaves

from rlsweep import make_config
from rlsweep.engine.population import (
    Efficiency,
    Population,
    ShardedPopulation,
    plan_swaps,
)

# CartPole-v1 DQN members that finish at very different times: a learner's episodes grow
# long, an untrained one's (tiny lr, fast greedy) stay at ~10 steps.
LEARNER = make_config(
    "dqn", hidden_dim=32, batch_size=16, buffer_size=2000, episodes=40, eval_episodes=0,
    lr=3e-3, epsilon_decay=0.9, target_update=10,
)  # fmt: skip
IDLER = LEARNER.replace(lr=1e-7, epsilon_decay=0.5)


def test_plan_swaps_evens_out_active_counts():
    a = lambda *x: np.array(x, bool)  # noqa: E731
    # 5 + 5 slots, the first shard finished: two of the busy shard's members move over
    swaps = plan_swaps([a(0, 0, 0, 0, 0), a(1, 1, 1, 1, 1)])
    assert len(swaps) == 2
    assert all(i == 1 and j == 0 for (i, _), (j, _) in swaps)
    # already balanced (counts differ by one at most): nothing moves
    assert plan_swaps([a(1, 0, 1), a(1, 1, 1)]) == []
    # the idle shard has no free slot to give: nothing can move
    assert plan_swaps([a(1, 1), a(0, 0, 0, 0)])[0][0][0] == 0
    assert plan_swaps([a(1, 1, 1, 1), a(1)]) == []
    # three shards: every count ends within one of the others
    active = [a(1, 1, 1, 1, 1, 1), a(0, 0, 0, 0, 0, 0), a(0, 1, 0, 0, 0, 0)]
    for (i, s), (j, t) in plan_swaps(active):
        active[i][s], active[j][t] = active[j][t], active[i][s]
    counts = [int(x.sum()) for x in active]
    assert sorted(counts) == [2, 2, 3]


def test_a_moved_member_trains_exactly_as_it_would_alone():
    """Two learners in one shard, two idlers in the other: the idlers finish first, a
    learner moves into the idle shard, and every member's returns, lengths, episode end
    steps and final parameters are what it gets trained alone."""
    cfgs, seeds = [IDLER, IDLER, LEARNER, LEARNER], [0, 1, 2, 3]
    pop = ShardedPopulation(cfgs, seeds, shards=2)
    res = pop.run(chunk_seconds=0.05, initial_budget=64)
    assert res.complete
    eff = res.extra["efficiency"]
    assert eff["rebalances"] >= 1 and eff["members_moved"] >= 1
    # the learners really did outlast the idlers by far
    assert res.total_steps[2:].min() > 3 * res.total_steps[:2].max()
    # and at least one member now sits in a slot of the other shard
    assert any(sorted(o.tolist()) != list(range(2 * k, 2 * k + 2)) for k, o in enumerate(pop.owner))
    for i, (c, s) in enumerate(zip(cfgs, seeds)):
        alone = Population([c], [s]).run(chunk_seconds=0.05)
        np.testing.assert_array_equal(res.returns[i], alone.returns[0])
        np.testing.assert_array_equal(res.lengths[i], alone.lengths[0])
        np.testing.assert_array_equal(res.end_steps[i], alone.end_steps[0])
        for x, y in zip(leaves(res.member_params(i)), leaves(alone.member_params(0))):
            np.testing.assert_array_equal(x, y)


def test_efficiency_counts_what_each_path_computes():
    class Part:
        def __init__(self, padded, skips):
            self.padded_size, self._skips = padded, skips

        def skips_idle(self):
            return self._skips

    z = lambda *x: np.array(x)  # noqa: E731
    # vmapped: every slot of a program runs as long as its longest member
    eff = Efficiency()
    eff.add([Part(3, False), Part(3, False)], [z(0, 0, 0), z(0, 0, 0)], [z(10, 2, 0), z(4, 4, 4)])
    assert (eff.useful, eff.computed, eff.capacity) == (24, 30 + 12, 2 * 30)
    # member by member: only the active members' steps; the capacity is the busiest
    eff = Efficiency()
    eff.add([Part(3, True), Part(3, True)], [z(0, 0, 0), z(0, 0, 0)], [z(10, 2, 0), z(4, 4, 4)])
    assert (eff.useful, eff.computed, eff.capacity) == (24, 24, 2 * 12)
    s = eff.summary()
    assert s["population_efficiency"] == 1.0 and s["core_utilisation"] == 1.0


def test_efficiency_of_more_programs_than_cores(monkeypatch):
    """One program per member on 2 cores: the cores could have done the busiest
    program's steps twice, or all the programs' steps where those are more."""
    import rlsweep.engine.population as population

    monkeypatch.setattr(population, "cores", lambda: 2)

    class Part:
        padded_size = 1

        def skips_idle(self):
            return True

    z = lambda *x: np.array(x)  # noqa: E731
    eff = Efficiency()
    five = [Part() for _ in range(5)]
    eff.add(five, [z(0)] * 5, [z(10), z(10), z(10), z(10), z(10)])
    assert (eff.useful, eff.capacity) == (50, 50)  # every core busy all the chunk
    eff = Efficiency()
    eff.add(five, [z(0)] * 5, [z(40), z(1), z(1), z(1), z(1)])
    assert (eff.useful, eff.capacity) == (44, 2 * 40)  # one straggler: a core idles
    eff = Efficiency()
    eff.add(five[:1], [z(0)], [z(10)])  # one program uses one core
    assert eff.summary()["core_utilisation"] == 1.0


@pytest.mark.slow  # about 40 s; benchmarks/population_efficiency.py measures it
def test_a_finished_member_computes_no_update(engine):
    """The member-by-member DQN step skips the update of a member with none due (its
    branch is not taken) and computes exactly what the masked update did; the efficiency
    figures say which work each one counted."""
    cfgs, seeds = [IDLER, LEARNER], [0, 1]
    out = {}
    for skip in (False, True):
        engine(skip_idle=skip)
        out[skip] = Population(cfgs, seeds).run(chunk_seconds=0.05)
    masked, skipped = out[False], out[True]
    np.testing.assert_array_equal(masked.returns, skipped.returns)
    for x, y in zip(leaves(masked.params), leaves(skipped.params)):
        np.testing.assert_array_equal(x, y)
    e0, e1 = masked.extra["efficiency"], skipped.extra["efficiency"]
    assert e0["useful_member_steps"] == e1["useful_member_steps"] == masked.total_steps.sum()
    assert e1["population_efficiency"] == 1.0
    # masked: the idler's slot computed for as long as the learner ran
    assert e0["population_efficiency"] < 0.75


def test_the_progress_bar_eta_follows_remaining_steps_not_episodes():
    """A straggler with 500-step episodes and a member with 20-step ones, on 2 cores: the
    time left is the straggler's remaining steps at one core's rate (an ETA from episodes
    would say a few seconds)."""
    from rlsweep.engine.population import ChunkInfo
    from rlsweep.monitor import ProgressBar

    def info(t, steps, done, cores=2):
        lengths = np.zeros((2, 500), np.int32)
        lengths[0], lengths[1] = 500, 20
        z = np.zeros((2, 500), np.float32)
        return ChunkInfo(
            np.array(done), np.array(steps), z, lengths, lengths, {}, np.zeros(2, bool),
            t, cores,
        )  # fmt: skip

    bar = ProgressBar(1000, "test", enabled=False)
    assert bar.remaining_seconds(info(10.0, [0, 0], [0, 0])) is None  # no rate yet
    # 8,000 member-steps in 40 s with both members busy: 100 per second per core
    left = bar.remaining_seconds(info(50.0, [4000, 4000], [400, 450]))
    # member 0: 100 episodes x 500 steps; member 1: 50 x 20; the straggler sets the pace
    assert left == pytest.approx(max((50_000 + 1_000) / 2, 50_000) / 100)
    # on one core the two share it
    bar = ProgressBar(1000, "test", enabled=False)
    bar.remaining_seconds(info(10.0, [0, 0], [0, 0], cores=1))
    left = bar.remaining_seconds(info(50.0, [4000, 4000], [400, 450], cores=1))
    assert left == pytest.approx(51_000 / 200)
    # all done: nothing left
    assert bar.remaining_seconds(info(60.0, [9000, 9000], [500, 500], cores=1)) == 0.0


def test_a_vmapped_program_shrinks_at_points_fixed_by_the_members(engine):
    """On the vmapped path (a GPU; here forced on the CPU) a finished slot computes as much
    as a running one, so the program shrinks: once half its slots are still active, the
    finished members retire and the rest go on in a program half the size. The point is
    fixed by the members' own steps, so the results do not depend on chunk sizes; members
    that finished before the first shrink are exactly what they are without repacking;
    every member's results come back in its own row."""
    cfgs = [IDLER, IDLER, IDLER, LEARNER]
    seeds = [0, 1, 2, 3]

    def run(repack, chunk_seconds, budget):
        engine(unroll=False, repack=repack)
        pop = ShardedPopulation(cfgs, seeds, shards=1)
        return pop.run(chunk_seconds=chunk_seconds, initial_budget=budget), pop

    a, pop = run(True, 0.05, 32)
    b, _ = run(True, 1.0, 5000)
    plain, _ = run(False, 0.05, 32)
    assert a.complete and b.complete and plain.complete
    assert (a.episodes_done == IDLER.episodes).all()
    assert a.extra["efficiency"]["programs_shrunk"] >= 1
    assert plain.extra["efficiency"]["programs_shrunk"] == 0
    assert pop.parts[0].padded_size < 4 and len(pop.retired) >= 1
    for x, y in ((a.returns, b.returns), (a.lengths, b.lengths), (a.end_steps, b.end_steps)):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(leaves(a.params), leaves(b.params)):
        np.testing.assert_array_equal(x, y)
    # the members that retired at the first shrink trained in the 4-slot program only
    first = pop.retired[0][0]
    assert len(first) >= 2
    for i in first:
        np.testing.assert_array_equal(a.returns[i], plain.returns[i])
        np.testing.assert_array_equal(a.lengths[i], plain.lengths[i])
    assert a.total_steps[3] > 3 * a.total_steps[:3].max()
    # with the finished slots gone, less was computed for the same useful steps
    ea, ep = a.extra["efficiency"], plain.extra["efficiency"]
    assert ea["useful_member_steps"] == a.total_steps.sum()
    assert ea["population_efficiency"] > ep["population_efficiency"] + 0.2


def test_the_run_summary_line_reports_the_efficiency():
    from rlsweep.experiment import efficiency_line

    eff = Efficiency()
    eff.useful, eff.computed, eff.capacity, eff.moved = 90, 100, 120, 3
    line = efficiency_line({"program": {"efficiency": eff.summary()}})
    assert line == (
        "population efficiency 90% (useful / computed member-steps), core utilisation 75%, "
        "3 member move(s) between shards"
    )
    eff.moved = 0  # one program per member: nothing moves, and the line says nothing of it
    line = efficiency_line({"program": {"efficiency": eff.summary()}})
    assert line.endswith("core utilisation 75%")
    assert efficiency_line({"program": {"efficiency": None}}) is None  # none recorded
    assert efficiency_line({}) is None  # a run folder from before


@pytest.mark.parametrize("unroll", [None, "0"])
def test_members_that_learn_together_shrink_only_into_a_program_where_they_still_do(unroll, engine):
    """Two shards of 20, vmapped: DQN's shrink when half their slots have finished
    (``floor`` 10). REINFORCE's members learn together and finish in the same round; on a
    CPU the next program down (16, written out one by one) would not learn together and
    compiles for long in the background, so they do not shrink. Where every program is
    vmapped (``EngineOptions(unroll=False)``, as on a GPU) they do."""
    engine(unroll=None if unroll is None else unroll == "1")
    floors = {}
    for algo in ("dqn", "reinforce"):
        cfg = make_config(algo, episodes=10, eval_episodes=0)
        pop = ShardedPopulation([cfg] * 40, list(range(40)), shards=2)
        floors[algo] = [p.floor for p in pop.parts]
    assert floors["dqn"] == [10, 10]
    assert floors["reinforce"] == ([0, 0] if unroll is None else [10, 10])


def test_swapping_rows_trades_exactly_those_rows_and_nothing_else():
    """``_swap_rows`` (NumPy, no compiling): row ``s`` of every leaf of one carry and row
    ``t`` of the other's trade places; every other row stays, bit for bit."""
    import jax.numpy as jnp

    from rlsweep.engine.population import _swap_rows

    rng = np.random.default_rng(0)
    a = {"w": jnp.asarray(rng.normal(size=(3, 4, 2)).astype(np.float32)),
         "n": jnp.arange(3, dtype=jnp.int32)}  # fmt: skip
    b = {"w": jnp.asarray(rng.normal(size=(2, 4, 2)).astype(np.float32)),
         "n": jnp.arange(10, 12, dtype=jnp.int32)}  # fmt: skip
    na, nb = _swap_rows(a, 2, b, 0)
    for k in a:
        want_a, want_b = np.array(a[k]), np.array(b[k])
        want_a[2], want_b[0] = np.array(b[k])[0], np.array(a[k])[2]
        np.testing.assert_array_equal(np.asarray(na[k]), want_a)
        np.testing.assert_array_equal(np.asarray(nb[k]), want_b)
        assert na[k].dtype == a[k].dtype and nb[k].shape == b[k].shape


def test_the_progress_bar_says_while_a_compilation_runs_and_for_how_long():
    """``progress.compiling`` around a compilation: the bar's postfix names it with its
    seconds while it runs (overlapping compilations: the first's), and goes back to the
    chunk's figures when the last one ends; a closed bar stops listening."""
    import io
    import threading
    import time

    from rlsweep import progress
    from rlsweep.monitor import ProgressBar

    bar = ProgressBar(10, "test")
    bar.bar.fp = io.StringIO()  # tqdm's stream: the test reads the postfix, not a terminal
    release, inner = threading.Event(), threading.Event()

    def second():
        with progress.compiling("the other program"):
            inner.set()
            release.wait(5)

    with progress.compiling("the x program (3 members)"):
        t = threading.Thread(target=second)
        t.start()
        inner.wait(5)
        time.sleep(1.3)  # the ticker writes every half second
        shown = bar.bar.postfix
        release.set()
        t.join()
    assert shown.startswith("compiling the x program (3 members), ")
    assert int(shown.rsplit(", ", 1)[1].split()[0]) >= 1
    assert "compiling" not in (bar.bar.postfix or "")
    bar.close()
    with progress.compiling("after close"):
        time.sleep(0.6)
    assert "compiling" not in (bar.bar.postfix or "")
