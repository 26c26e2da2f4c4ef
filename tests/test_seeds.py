"""Seeds are independent streams; populations do not change what a member computes."""

import jax
import numpy as np
import pytest
from helpers import leaves

from rlsweep import make_config
from rlsweep.engine.population import Population


def _train(cfgs, seeds):
    pop = Population(cfgs, seeds)
    return pop, pop.run(chunk_seconds=0.2)


CASES = {
    "dqn": make_config(
        "dqn",
        hidden_dim=32,
        batch_size=16,
        buffer_size=2000,  # test_checkpoint.py's and test_rebalance.py's learner's shapes
        episodes=12,
        eval_episodes=0,
        lr=3e-3,
        epsilon_decay=0.98,
    ),
    "reinforce": make_config(
        "reinforce", baseline="td0", hidden_dim=32, episodes=15, eval_episodes=0, lr_policy=3e-3
    ),
}


# DQN: test_sharded_population_equals_one_program and test_rebalance check its members
@pytest.mark.parametrize("algo", [pytest.param("dqn", marks=pytest.mark.slow), "reinforce"])
def test_seeds_population_and_determinism(algo):
    cfg = CASES[algo]
    other = cfg.replace(**({"lr": 1e-3} if algo == "dqn" else {"lr_policy": 1e-2}))
    # a population of three members: two seeds of cfg, and seed 1 of another traced config
    pop, res = _train([cfg, cfg, other], [0, 1, 1])
    init = pop.init()
    p0, p1 = (
        leaves(jax.tree.map(lambda x, i=i: x[i], pop.program.policy_params(init))) for i in (0, 1)
    )
    # different seeds: different initial parameters and different returns
    assert any(not np.array_equal(a, b) for a, b in zip(p0, p1))
    assert not np.array_equal(res.returns[0], res.returns[1])
    # the same member trained alone equals the member trained inside the population
    for i, (c, s) in enumerate([(cfg, 1), (other, 1)], start=1):
        _, alone = _train([c], [s])
        np.testing.assert_array_equal(alone.returns[0], res.returns[i])
        np.testing.assert_array_equal(alone.lengths[0], res.lengths[i])
        for a, b in zip(leaves(alone.member_params(0)), leaves(res.member_params(i))):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # same seed, same config: identical results (bit for bit), whatever the chunking
    pop2 = Population([cfg, cfg, other], [0, 1, 1])
    again = pop2.run(chunk_seconds=5.0, initial_budget=3)
    np.testing.assert_array_equal(again.returns, res.returns)
    for a, b in zip(leaves(again.params), leaves(res.params)):
        np.testing.assert_array_equal(a, b)
    # members with the same seed but other traced values really train differently
    assert not np.array_equal(res.returns[1], res.returns[2]) or any(
        not np.array_equal(a, b)
        for a, b in zip(leaves(res.member_params(1)), leaves(res.member_params(2)))
    )


def test_frozen_members_stop_while_others_finish():
    short = CASES["reinforce"]  # three members: the program of the tests above and below
    pop = Population([short] * 3, [0, 1, 2])
    carry = pop.init()
    carry = pop.advance(carry, 1000)
    assert np.all(np.asarray(carry.episode) == 15)
    before = leaves(pop.program.policy_params(carry))
    steps = np.asarray(carry.total_steps).copy()
    carry = pop.advance(carry, 5)  # nothing left to do: members stay frozen
    np.testing.assert_array_equal(np.asarray(carry.total_steps), steps)
    for a, b in zip(before, leaves(pop.program.policy_params(carry))):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow  # about 1 min; the padded shards of test_sharded_population_equals_one_program
def test_phantom_padding_changes_nothing():
    cfg = CASES["reinforce"].replace(episodes=6)
    _, plain = _train([cfg, cfg], [3, 4])
    pop = Population([cfg, cfg], [3, 4], pad_to=4)
    padded = pop.run()
    assert pop.padded_size == 4 and padded.returns.shape[0] == 2
    np.testing.assert_array_equal(padded.returns, plain.returns)
    np.testing.assert_array_equal(padded.total_steps, plain.total_steps)
    assert not padded.diverged.any()


def test_unrolled_and_vmapped_dqn_updates_agree(engine):
    """The CPU path (members' updates written out one by one) and the vmapped path (GPUs,
    large populations) train the same members: returns bit for bit, parameters to
    float32 rounding, with different traced values side by side."""
    cfg = CASES["dqn"]
    cfgs = [cfg, cfg.replace(lr=1e-3, target_update=3), cfg.replace(aggregation="max")]
    results = {}
    for mode in ("1", "0"):
        engine(unroll=mode == "1")
        _, results[mode] = _train(cfgs, [0, 1, 2])
    np.testing.assert_array_equal(results["1"].returns, results["0"].returns)
    np.testing.assert_array_equal(results["1"].lengths, results["0"].lengths)
    for a, b in zip(leaves(results["1"].params), leaves(results["0"].params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "algo, pad_to",
    [
        pytest.param("dqn", 4, marks=pytest.mark.slow),  # pad_to: as the tune tests' programs
        ("dqn", None),
        # covered by the full-budget population test's twelve members over two shards
        pytest.param("reinforce", None, marks=pytest.mark.slow),
    ],
)
def test_sharded_population_equals_one_program(algo, pad_to):
    """A population split into shards that run in threads (the CPU path) trains every
    member exactly as one program does: uneven shards padded to one size, sharing one
    program (a sweep's ``pad_to``), or without ``pad_to``, shards of their own sizes, two
    programs."""
    from rlsweep.engine.population import ShardedPopulation

    cfg = CASES[algo]
    other = cfg.replace(**({"lr": 1e-3} if algo == "dqn" else {"lr_policy": 1e-2}))
    cfgs, seeds = [cfg, other, cfg], [0, 1, 2]
    one = Population(cfgs, seeds).run(chunk_seconds=0.2)
    sharded = ShardedPopulation(cfgs, seeds, pad_to=pad_to, shards=2)
    assert [p.size for p in sharded.parts] == [2, 1]
    padded = bool(pad_to)
    assert [p.padded_size for p in sharded.parts] == ([2, 2] if padded else [2, 1])
    assert sharded.padded_size == (4 if padded else 3)
    res = sharded.run(chunk_seconds=0.2)
    assert res.returns.shape == one.returns.shape and res.complete
    np.testing.assert_array_equal(res.returns, one.returns)
    np.testing.assert_array_equal(res.lengths, one.lengths)
    np.testing.assert_array_equal(res.episodes_done, one.episodes_done)
    for a, b in zip(leaves(res.params), leaves(one.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU's layout")
@pytest.mark.parametrize("algo", ["dqn", "reinforce"])
def test_a_cpu_population_runs_one_program_per_member(algo):
    """On a CPU the engine runs every member as a program of its own, all of them one
    compiled executable (a sweep's ``pad_to`` adds no phantom), and each member trains
    exactly as it does in one program of them all; the compilation notice names one
    member's program."""
    from rlsweep import progress
    from rlsweep.engine.population import _PROGRAMS, make_population

    cfg = CASES[algo]
    other = cfg.replace(**({"lr": 1e-3} if algo == "dqn" else {"lr_policy": 1e-2}))
    cfgs, seeds = [cfg, other, cfg], [0, 1, 2]
    _PROGRAMS.clear()  # compiled here, so that its notice is heard
    for pad_to in (None, 4):
        pop = make_population(cfgs, seeds, pad_to=pad_to)
        assert [p.padded_size for p in pop.parts] == [1, 1, 1]
    heard = []
    stop = progress.listen(lambda what, _t: heard.append(what))
    try:
        pop.compile(pop.init())
    finally:
        stop()
    assert f"the {algo} program (1 member)" in heard
    assert len({id(p._chunk) for p in pop.parts}) == 1
    res = pop.run(chunk_seconds=0.2)
    one = Population(cfgs, seeds).run(chunk_seconds=0.2)
    assert res.complete and res.extra["shards"] == 3
    np.testing.assert_array_equal(res.returns, one.returns)
    np.testing.assert_array_equal(res.lengths, one.lengths)
    for a, b in zip(leaves(res.params), leaves(one.params)):
        np.testing.assert_array_equal(a, b)


FULL = {
    # the full 500-episode budget on small networks: long enough for the last-bit
    # differences of a population-dependent computation to change actions (they did from
    # episode ~110 for REINFORCE at H64 before members' samples and updates were
    # written out one by one)
    "reinforce": make_config(
        "reinforce", hidden_dim=16, episodes=500, eval_episodes=0, lr_policy=3e-3
    ),
    "reinforce-td0": make_config(
        "reinforce", baseline="td0", hidden_dim=16, episodes=500, eval_episodes=0,
        lr_policy=3e-3, lr_value=3e-3, grad_var_every=0,
    ),
    "dqn": make_config(
        "dqn", hidden_dim=16, batch_size=16, buffer_size=2000, episodes=500, max_steps=40,
        eval_episodes=0, lr=3e-3, epsilon_decay=0.98,
    ),
}  # fmt: skip


@pytest.mark.parametrize(
    "name",
    [
        # the TD(0) case runs the same per-member sampling and updates, and the value net
        pytest.param("reinforce", marks=pytest.mark.slow),
        # about 80 s; the default suite's short population tests check the same claim
        pytest.param("reinforce-td0", marks=pytest.mark.slow),
        pytest.param("dqn", marks=pytest.mark.slow),
    ],
)
def test_a_seed_does_not_depend_on_its_population_over_the_full_budget(name):
    """Seed 1 trained alone, as one of 3 members (one program), and as one of 12 members
    over two shards (the CPU's threads): the same returns and lengths in every one of its
    500 episodes, and the same final parameters (bit for bit for REINFORCE, whose members
    are written out one by one; DQN's matching returns bound its parameters to float32
    rounding)."""
    from rlsweep.engine.population import ShardedPopulation

    cfg = FULL[name]
    other = cfg.replace(**({"lr": 1e-3} if name == "dqn" else {"lr_policy": 1e-2}))
    alone = Population([cfg], [1]).run(chunk_seconds=2.0)
    three = Population([cfg, cfg, other], [0, 1, 2]).run(chunk_seconds=2.0)
    twelve = ShardedPopulation([other] + [cfg] * 11, [7] + list(range(11)), shards=2).run(
        chunk_seconds=2.0
    )
    assert alone.complete and three.complete and twelve.complete
    assert (alone.episodes_done == 500).all()
    for res, i in ((three, 1), (twelve, 2)):
        np.testing.assert_array_equal(res.returns[i], alone.returns[0])
        np.testing.assert_array_equal(res.lengths[i], alone.lengths[0])
        for a, b in zip(leaves(res.member_params(i)), leaves(alone.member_params(0))):
            if name == "dqn":
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
            else:
                np.testing.assert_array_equal(a, b)
    # and the seeds really differ from each other
    assert not np.array_equal(three.returns[0], three.returns[1])
