"""PPO (docs/algorithms.md, "PPO"): its pieces against hand-computed values, probe
environments with known values, the engine's lanes, and learning on CartPole-v1."""

import random

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium import spaces
from helpers import leaves

from rlsweep import make_config
from rlsweep.algos import ppo
from rlsweep.config import ConfigError
from rlsweep.engine.population import Population, make_population


def test_gae_by_hand_through_a_termination_and_a_truncation():
    # one lane, 4 steps: step 1 ends its episode at a terminal state, step 2 at a time
    # limit (its next observation is not terminal, so it bootstraps from V(s'_2))
    r = jnp.array([1.0, 2.0, 3.0, 4.0])
    v = jnp.array([0.5, 0.6, 0.7, 0.8])
    v_next = jnp.array([0.6, 9.0, 5.0, 0.9])  # V(s'_t), the true next observations
    term = jnp.array([0.0, 1.0, 0.0, 0.0])
    done = jnp.array([0.0, 1.0, 1.0, 0.0])
    g, lam = 0.9, 0.5
    d3 = 4.0 + g * 0.9 - 0.8
    d2 = 3.0 + g * 5.0 - 0.7  # truncated: bootstraps from V(s'_2) = 5
    d1 = 2.0 - 0.6  # terminal: no bootstrap (V(s'_1) = 9 is ignored)
    d0 = 1.0 + g * 0.6 - 0.5
    a3, a2, a1 = d3, d2, d1  # the recursion is cut after steps 1 and 2
    a0 = d0 + g * lam * a1
    adv, ret = ppo.gae(r, v, v_next, term, done, g, lam)
    np.testing.assert_allclose(adv, [a0, a1, a2, a3], rtol=1e-6)
    np.testing.assert_allclose(ret, np.array([a0, a1, a2, a3]) + np.asarray(v), rtol=1e-6)
    # lanes are independent: two copies side by side give the same columns
    two = ppo.gae(*(jnp.stack([x, x], 1) for x in (r, v, v_next, term, done)), g, lam)[0]
    np.testing.assert_allclose(two, np.stack([adv, adv], 1), rtol=1e-6)


def test_the_clipped_surrogate_inside_and_outside_the_clip_range():
    ratio = jnp.array([1.1, 1.5, 0.5, 1.5, 0.5])
    adv = jnp.array([2.0, 2.0, 2.0, -1.0, -1.0])
    # inside: -A r; A > 0, r above 1 + eps: clipped at 1.2 (no gain from pushing further);
    # A > 0, r below: unclipped (the pessimistic bound); A < 0, r above: unclipped; A < 0,
    # r below 1 - eps: clipped at 0.8
    expected = [-2.2, -2.4, -1.0, 1.5, 0.8]
    for i, e in enumerate(expected):
        got = ppo.clipped_surrogate(ratio[i : i + 1], adv[i : i + 1], 0.2)
        np.testing.assert_allclose(got, e, rtol=1e-6)
    np.testing.assert_allclose(ppo.clipped_surrogate(ratio, adv, 0.2), np.mean(expected), 1e-6)


def test_advantage_normalisation_and_the_learning_rate_anneal():
    a = ppo.normalise(jnp.array([1.0, 2.0, 3.0, 6.0]))
    np.testing.assert_allclose([a.mean(), a.std()], [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(a, (np.array([1, 2, 3, 6.0]) - 3) / np.std([1, 2, 3, 6.0]), 1e-5)
    hp = {"lr": jnp.float32(1e-3), "anneal_steps": jnp.int32(1000), "anneal_lr": jnp.int32(1)}
    got = [float(ppo.lr_at(hp, jnp.int32(t))) for t in (0, 250, 1000, 5000)]
    np.testing.assert_allclose(got, [1e-3, 7.5e-4, 0.0, 0.0], atol=1e-12)
    hp["anneal_lr"] = jnp.int32(0)
    assert float(ppo.lr_at(hp, jnp.int32(5000))) == pytest.approx(1e-3)


def test_value_clipping_takes_the_larger_loss():
    v, v_old, ret = jnp.array([2.0]), jnp.array([1.0]), jnp.array([3.0])
    # clipped prediction 1.2: (1.2 - 3)^2 = 3.24 > (2 - 3)^2 = 1
    np.testing.assert_allclose(ppo.value_loss(v, v_old, ret, 0.2, 1), 0.5 * 3.24, rtol=1e-6)
    np.testing.assert_allclose(ppo.value_loss(v, v_old, ret, 0.2, 0), 0.5, rtol=1e-6)


def _train(env, episodes, seeds=(0, 1), **kw):
    args = dict(env=env, episodes=episodes, seeds=len(seeds), eval_episodes=0, hidden_dim=16)
    cfg = make_config("ppo", **{**args, **kw})
    pop = make_population([cfg] * len(seeds), list(seeds))  # one member's program
    return pop, pop.run(chunk_seconds=1.0)


def test_probe_bandit_the_policy_picks_the_rewarded_action_and_the_value_is_its_reward():
    pop, res = _train("probe/ActionReward-v0", 600, num_envs=4, num_steps=8, lr=3e-3,
                      anneal_lr=False, ent_coef=0.0)  # fmt: skip
    static, obs = pop.program.static, jnp.zeros((1,))
    for i in range(2):
        params = jax.tree.map(jnp.asarray, res.member_params(i))
        p = jax.nn.softmax(ppo.logits_of(static, params, obs))
        assert float(p[1]) > 0.95, p
        # V(0) -> E[r] under the (nearly greedy) policy
        assert abs(float(ppo.value_of(static, params, obs)) - float(p[1])) < 0.05
    assert res.returns[:, -50:].mean() > 0.95


def test_probe_two_step_the_value_head_learns_the_discount():
    # reward 1 at the second step: V(s_0) = gamma, V(s_1) = 1
    pop, res = _train("probe/TwoStepDiscount-v0", 1000, num_envs=4, num_steps=8, lr=3e-3,
                      gamma=0.9, anneal_lr=False)  # fmt: skip
    static = pop.program.static
    for i in range(2):
        params = jax.tree.map(jnp.asarray, res.member_params(i))
        v = ppo.value_of(static, params, jnp.array([[0.0], [1.0]]))
        np.testing.assert_allclose(np.asarray(v), [0.9, 1.0], atol=0.05)


def test_lanes_fill_one_log_and_count_every_lanes_steps():
    # probe/Counter-v0 never terminates: every episode is truncated at max_steps, so with
    # 3 lanes the member ends 3 episodes every 5 steps, and the budget cuts the last step's
    pop, res = _train("probe/Counter-v0", 7, seeds=(0,), num_envs=3, num_steps=4, max_steps=5)
    np.testing.assert_array_equal(res.lengths[0], [5] * 7)
    # episodes 0-2 end at the member's 15th environment step (5 steps of 3 lanes), 3-5 at
    # its 30th; the 7th at the 45th, where the other two lanes' episodes are not logged
    np.testing.assert_array_equal(res.end_steps[0], [15, 15, 15, 30, 30, 30, 45])
    assert int(res.total_steps[0]) == 45


def test_a_member_alone_equals_the_member_in_a_population():
    """Bit for bit on a CPU, where the population learns member by member
    (``engine.cycle.learn_population``)."""
    from rlsweep.engine.population import engine_path

    # 3 lanes x 2 actions: a member's rows do not fill whole vector registers, where a
    # vmapped transcendental would round differently for other population sizes
    cfg = make_config("ppo", episodes=25, eval_episodes=0, num_envs=3, num_steps=16)
    other = cfg.replace(lr=3e-4, clip_coef=0.1)
    pop = Population([cfg, cfg, other], [0, 1, 1])
    assert engine_path(pop)["independent_of_population"]  # what summary.json records
    three = pop.run(chunk_seconds=0.5)
    assert not np.array_equal(three.returns[0], three.returns[1])
    # seed 1 of `other`, beside members of other traced values, alone
    alone = Population([other], [1]).run(chunk_seconds=0.5)
    np.testing.assert_array_equal(alone.returns[0], three.returns[2])
    np.testing.assert_array_equal(alone.end_steps[0], three.end_steps[2])
    for a, b in zip(leaves(alone.member_params(0)), leaves(three.member_params(2))):
        np.testing.assert_array_equal(a, b)


def test_a_rollout_that_does_not_split_into_minibatches_gets_one_line():
    with pytest.raises(ConfigError, match=r"num_minibatches=3 does not divide .* = 256"):
        make_config("ppo", num_minibatches=3)
    with pytest.raises(ConfigError, match="lr=-0.1 is out of range"):
        make_config("ppo", lr=-0.1)


def _last20_within(res, budget):
    out = []
    for i in range(res.returns.shape[0]):
        k = int(np.searchsorted(res.end_steps[i], budget, side="right"))
        assert k >= 20, "fewer than 20 episodes within the budget"
        out.append(res.returns[i, k - 20 : k].mean())
    return np.array(out)


@pytest.mark.parametrize(
    "env, backend, episodes, goal",
    [
        pytest.param("CartPole-v1", "fused", 220, 400.0, marks=pytest.mark.slow),  # a minute
        pytest.param("Acrobot-v1", "fused", 300, -120.0, marks=pytest.mark.slow),
        # Gymnasium's own CartPole, stepped from Python, 8 lanes per seed
        pytest.param("CartPole-v1", "host", 220, 400.0, marks=pytest.mark.slow),
    ],
)
def test_the_defaults_learn_within_100k_steps_per_seed(env, backend, episodes, goal):
    """Issue 15's goal: with the defaults, 5 seeds, the mean of the last 20 episodes that
    end within 100k environment steps of each seed."""
    from rlsweep.engine.host import HostPopulation

    cfg = make_config("ppo", env=env, episodes=episodes, seeds=5, eval_episodes=0,
                      backend=backend)  # fmt: skip
    engine = Population if backend == "fused" else HostPopulation
    res = engine([cfg] * 5, list(range(5))).run(chunk_seconds=2.0)
    last = _last20_within(res, 100_000)
    assert last.mean() >= goal, last


@pytest.mark.parametrize(
    "backend, lanes, episodes", [("fused", 4, 100), ("host", 1, 60), ("host", 3, 90)]
)
def test_a_stopped_run_resumes_exactly_and_logs_the_five_losses(backend, lanes, episodes, tmp_path):
    from test_checkpoint import train_in_pieces

    from rlsweep.experiment import train_together

    cfg = make_config("ppo", backend=backend, episodes=episodes, seeds=2, eval_episodes=0,
                      num_envs=lanes, num_steps=32, hidden_dim=16)  # fmt: skip
    (whole,) = train_together([cfg], evaluate=False, chunk_seconds=0.05)
    assert sorted(whole.metrics) == sorted(
        f"losses/{k}" for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac")
    )
    # an episode's losses are the mean over the updates since the member's last episode
    # ended: NaN where none came between (lanes end episodes faster than rollouts fill)
    kl = whole.metrics["losses/approx_kl"]
    assert (np.isfinite(kl).sum(1) >= 3).all() and (kl[np.isfinite(kl)] > -1e-6).all()
    assert np.isnan(kl[:, 0]).all()  # no update before the first rollout is full
    # a fused piece stops after its first chunk: the run's first chunk is PPO's first
    # budget of 256 steps whatever the clock says, fewer than 100 episodes over 4 lanes
    # take, so there are two pieces at least. The host engine checkpoints where its
    # members stand, so a piece advances by its two chunks only: longer chunks keep the
    # pieces few.
    seconds, chunks = (0.05, 1) if backend == "fused" else (0.3, 2)
    run, pieces = train_in_pieces(cfg, tmp_path / "ckpt", chunk_seconds=seconds, chunks=chunks)
    assert pieces >= 2
    np.testing.assert_array_equal(run.returns, whole.returns)
    for k in whole.metrics:
        np.testing.assert_array_equal(run.metrics[k], whole.metrics[k])


class _LaneTwin(gymnasium.Env):
    """The Gymnasium twin of ``_lane_twin_jax``: observation t, reward 1 for action t % 2,
    terminated by action 0 from t = 2 on, or at t = 6. Its episodes depend on the policy,
    so the lanes end in a varying order."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        reward = float(action == self.t % 2)
        self.t += 1
        terminated = (action == 0 and self.t >= 2) or self.t >= 6
        return np.full(1, self.t, np.float32), reward, terminated, False, {}


class _OwnRandom(_LaneTwin):
    """Draws its first observation from Python's generator, not ``np_random``."""

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.full(1, random.random(), np.float32), {}


def _lane_twin_jax():
    from rlsweep.envs.jax_envs import JaxEnv

    def step(key, t, action):
        reward = (action == t % 2).astype(jnp.float32)
        t = t + 1
        done = ((action == 0) & (t >= 2)) | (t >= 6)
        return jnp.full((1,), t, jnp.float32), t, reward, done

    reset = lambda key: (jnp.zeros((1,), jnp.float32), jnp.int32(0))  # noqa: E731
    return JaxEnv("probe/LaneTwin-v0", 1, 2, reset, step, time_limit=10_000)


BOX_LOW, BOX_HIGH = np.array([-1.0, 0.0], np.float32), np.array([1.0, 2.0], np.float32)


class _BoxTwin(gymnasium.Env):
    """A continuous twin: actions in Box([-1, 0], [1, 2]); reward 1 where the first
    coordinate is above 0.3, and the episode terminates from t = 2 on where the second is
    above 1.5, or at t = 6. It raises on an action outside its box, or of another shape
    or dtype, so the host engine must clip the agent's actions as the JAX twin does."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = spaces.Box(BOX_LOW, BOX_HIGH, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        if not (action.dtype == np.float32 and self.action_space.contains(action)):
            raise ValueError(f"action {action!r} is not in the action space")
        self.t += 1
        terminated = bool(action[1] > 1.5 and self.t >= 2) or self.t >= 6
        return np.full(1, self.t, np.float32), float(action[0] > 0.3), terminated, False, {}


def _box_twin_jax():
    from rlsweep.envs.jax_envs import JaxEnv

    def step(key, t, action):
        action = jnp.clip(action, BOX_LOW, BOX_HIGH)
        t = t + 1
        done = ((action[1] > 1.5) & (t >= 2)) | (t >= 6)
        return jnp.full((1,), t, jnp.float32), t, (action[0] > 0.3).astype(jnp.float32), done

    reset = lambda key: (jnp.zeros((1,), jnp.float32), jnp.int32(0))  # noqa: E731
    bounds = (tuple(BOX_LOW.tolist()), tuple(BOX_HIGH.tolist()))
    return JaxEnv("probe/BoxTwin-v0", 1, 0, reset, step, 10_000, (1,), (2,), bounds)


@pytest.fixture
def twins(monkeypatch):
    from rlsweep.envs import jax_envs

    monkeypatch.setitem(jax_envs.PROBES, "probe/LaneTwin-v0", _lane_twin_jax)
    monkeypatch.setitem(jax_envs.PROBES, "probe/BoxTwin-v0", _box_twin_jax)
    for name, cls in (("LaneTwin", _LaneTwin), ("OwnRandom", _OwnRandom), ("BoxTwin", _BoxTwin)):
        if f"rlsweep_test/{name}-v0" not in gymnasium.registry:
            gymnasium.register(f"rlsweep_test/{name}-v0", entry_point=cls)


def test_the_host_engine_steps_lanes_as_the_fused_engine_does(twins):
    """The same environment in JAX and in Gymnasium, 3 lanes: the host engine's members
    act, log and learn as the fused engine's do, episode for episode."""
    from rlsweep.engine.host import HostPopulation

    args = dict(episodes=120, seeds=2, eval_episodes=0, num_envs=3, num_steps=8,
                hidden_dim=16, max_steps=5, lr=3e-3)  # fmt: skip
    fused_cfg = make_config("ppo", env="probe/LaneTwin-v0", **args)
    host_cfg = make_config("ppo", env="rlsweep_test/LaneTwin-v0", backend="host", **args)
    fused = make_population([fused_cfg] * 2, [0, 1]).run(chunk_seconds=1.0)
    host = HostPopulation([host_cfg] * 2, [0, 1]).run(chunk_seconds=1.0)
    assert (fused.lengths < 5).any() and (fused.lengths == 5).any()  # ends and truncations
    assert fused.returns[:, -20:].mean() > fused.returns[:, :20].mean() + 1  # it learns
    np.testing.assert_array_equal(host.returns, fused.returns)
    np.testing.assert_array_equal(host.lengths, fused.lengths)
    np.testing.assert_array_equal(host.end_steps, fused.end_steps)
    np.testing.assert_array_equal(host.total_steps, fused.total_steps)
    for k in fused.metrics:  # NaN where no update came between two episode ends
        np.testing.assert_allclose(host.metrics[k], fused.metrics[k], rtol=1e-4, atol=1e-6)
    for a, b in zip(leaves(host.member_params(1)), leaves(fused.member_params(1))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_the_host_engine_carries_continuous_actions_as_the_fused_engine_does(twins, tmp_path):
    """PPO's Gaussian policy on the continuous twins, 3 lanes: the host engine clips each
    action to the Gymnasium box (the environment raises otherwise) and its members act,
    log and learn as the fused engine's do; a host run stopped and resumed from its
    checkpoints replays the continuous actions to the same results."""
    from test_checkpoint import train_in_pieces

    from rlsweep.engine.host import HostPopulation
    from rlsweep.envs.gym_host import check_gym_env

    info = check_gym_env("rlsweep_test/BoxTwin-v0", "ppo")
    assert (info.n_actions, info.action_dim, info.bounds) == (0, 2, ((-1, 0), (1, 2)))
    args = dict(episodes=120, seeds=2, eval_episodes=0, num_envs=3, num_steps=8,
                hidden_dim=16, max_steps=5, lr=3e-3)  # fmt: skip
    fused_cfg = make_config("ppo", env="probe/BoxTwin-v0", **args)
    host_cfg = make_config("ppo", env="rlsweep_test/BoxTwin-v0", backend="host", **args)
    fused = make_population([fused_cfg] * 2, [0, 1]).run(chunk_seconds=1.0)
    pop = HostPopulation([host_cfg] * 2, [0, 1])
    host = pop.run(chunk_seconds=1.0)
    assert (fused.lengths < 5).any() and (fused.lengths == 5).any()  # ends and truncations
    assert fused.returns[:, -20:].mean() > fused.returns[:, :20].mean() + 0.5  # it learns
    np.testing.assert_array_equal(host.returns, fused.returns)
    np.testing.assert_array_equal(host.lengths, fused.lengths)
    np.testing.assert_array_equal(host.end_steps, fused.end_steps)
    for k in fused.metrics:
        np.testing.assert_allclose(host.metrics[k], fused.metrics[k], rtol=1e-4, atol=1e-6)
    for a, b in zip(leaves(host.member_params(1)), leaves(fused.member_params(1))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    greedy = np.asarray(pop.greedy_fn()(host.params, np.ones((2, 4, 1), np.float32)))
    assert greedy.shape == (2, 4, 2) and greedy.dtype == np.float32

    run, pieces = train_in_pieces(host_cfg.replace(seeds=1), tmp_path / "ckpt", 0.02)
    whole = HostPopulation([host_cfg.replace(seeds=1)], [0]).run(chunk_seconds=1.0)
    assert pieces > 2
    np.testing.assert_array_equal(run.returns[0], whole.returns[0])
    np.testing.assert_array_equal(run.lengths[0], whole.lengths[0])


def test_a_host_checkpoint_of_an_environment_that_cannot_be_replayed_is_refused(twins, tmp_path):
    from test_checkpoint import train_in_pieces

    from rlsweep.engine.checkpoint import CheckpointError

    cfg = make_config("ppo", env="rlsweep_test/OwnRandom-v0", backend="host", episodes=400,
                      seeds=1, eval_episodes=0, num_envs=2, num_steps=8, hidden_dim=16)  # fmt: skip
    with pytest.raises(CheckpointError, match="does not replay to the saved state"):
        train_in_pieces(cfg, tmp_path / "ckpt", chunk_seconds=0.02)
    assert (tmp_path / "ckpt").exists()  # kept: --fresh discards it


def test_curves_on_environment_steps_interpolate_each_seed_onto_one_grid():
    from rlsweep.analysis.plots import on_steps

    returns = np.array([[10.0, 20.0, 30.0], [0.0, 100.0, 200.0]])
    ends = np.array([[10, 20, 40], [5, 30, 50]])
    grid, r = on_steps(returns, ends, points=4)
    np.testing.assert_allclose(grid, [10, 20, 30, 40])  # every seed ended an episode by 10
    np.testing.assert_allclose(r[0], [10, 20, 25, 30])
    np.testing.assert_allclose(r[1], [20, 60, 100, 150])


def test_a_member_whose_update_blows_up_is_frozen_and_the_others_do_not_notice():
    cfg = make_config("ppo", episodes=12, eval_episodes=0, num_envs=2, num_steps=16,
                      hidden_dim=16)  # fmt: skip
    wild = cfg.replace(lr=1e30, anneal_lr=False)
    pop = Population([cfg, wild], [0, 0]).run(chunk_seconds=0.5)
    assert pop.diverged.tolist() == [False, True]
    assert pop.episodes_done[1] < 12 and pop.episodes_done[0] == 12
    alone = Population([cfg], [0]).run(chunk_seconds=0.5)
    np.testing.assert_array_equal(alone.returns[0], pop.returns[0])
    # the frozen member keeps the last finite parameters
    assert all(np.isfinite(x).all() for x in leaves(pop.member_params(1)))


def test_the_cli_trains_ppo_with_its_own_defaults_and_says_so(capsys):
    from rlsweep.cli import _config_from_args, build_parser

    parser = build_parser()
    cfg = _config_from_args(parser.parse_args(["train", "--algo", "ppo", "--num-envs", "4"]))
    assert (cfg.num_envs, cfg.gamma, cfg.hidden_dim, cfg.lr) == (4, 0.98, 64, 1e-3)
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "discount factor (default: 0.99; ppo: 0.98)" in text
    assert "(default: 128; ppo: 64; sac: 256)" in text


@pytest.mark.slow  # about 90 s: the host engine steps Gymnasium from Python
def test_the_host_engine_learns_cartpole_with_one_copy_per_seed():
    from rlsweep.experiment import train_together

    cfg = make_config("ppo", env="CartPole-v1", backend="host", num_envs=1, num_steps=128,
                      num_minibatches=4, seeds=3, episodes=150, eval_episodes=0)  # fmt: skip
    (run,) = train_together([cfg], evaluate=False)
    assert run.complete and not run.diverged.any()
    assert run.returns[:, -20:].mean() >= 400, run.returns[:, -20:].mean(1)
    assert run.returns[:, :10].mean() < 60  # it started from a poor policy


@pytest.mark.slow  # about 1-2 min: the full default budget, 500 episodes
def test_a_member_alone_equals_the_member_in_a_population_over_the_full_budget():
    cfg = make_config("ppo", eval_episodes=0, num_envs=3)
    other = cfg.replace(lr=3e-4)
    three = Population([cfg, cfg, other], [0, 1, 1]).run(chunk_seconds=2.0)
    alone = Population([other], [1]).run(chunk_seconds=2.0)
    assert (alone.episodes_done == 500).all() and three.complete
    np.testing.assert_array_equal(alone.returns[0], three.returns[2])
    np.testing.assert_array_equal(alone.end_steps[0], three.end_steps[2])
    for a, b in zip(leaves(alone.member_params(0)), leaves(three.member_params(2))):
        np.testing.assert_array_equal(a, b)


def test_inits_hand_lapack_one_matrix_at_a_time():
    """PPO's orthogonal init takes QR decompositions. Vmapped over members, LAPACK got a
    batch that jaxlib's CPU kernel splits over XLA's thread pool and waits for, and with
    every pool thread in such a wait the process hung (``population.init_members``). The
    fused and host inits hand it one matrix at a time."""
    import re

    from rlsweep.engine.host import _init_fn

    pop = Population([make_config("ppo", episodes=5, eval_episodes=0)] * 3, [0, 1, 2])
    host_init = _init_fn(pop.program.algorithm, pop.program.static)
    for fn in (pop._init, host_init):
        text = fn.lower(pop.keys, pop.hp).compile().as_text()
        shapes = re.findall(
            r"custom-call\(.*lapack_sgeqrf_ffi.*operand_layout_constraints=\{f32\[([\d,]+)\]", text
        )
        assert len(shapes) >= 6 and all(s.count(",") == 1 for s in shapes), shapes


def test_learning_together_changes_nothing_where_members_fall_due_together(engine):
    """``EngineHints.learns_together`` on an algorithm whose members fall due on the same
    step anyway (PPO's rollouts of one length, two lanes each): vmapped, the members that
    wait and learn together in the next round compute what they compute learning at once,
    bit for bit, and each update's metrics land on the episodes of the lanes that ended on
    the step it fell due (``StepProgram._rows``)."""
    from rlsweep.algos import builtin
    from rlsweep.algos.base import EngineHints, register

    engine(unroll=False)
    cfg = make_config("ppo", episodes=30, eval_episodes=0, num_envs=2, num_steps=16,
                      hidden_dim=16)  # fmt: skip
    cfgs, seeds = [cfg, cfg.replace(lr=1e-3)], [0, 3]
    at_once = Population(cfgs, seeds)
    assert not at_once.program.waits(2)
    want = at_once.run(chunk_seconds=0.2)

    class Together(builtin.PPO):
        hints = EngineHints(learns_together=True)

    register(Together())  # a new registration: the compiled-program cache does not hold it
    try:
        pop = Population(cfgs, seeds)
        assert pop.program.waits(2)
        got = pop.run(chunk_seconds=0.2)
    finally:
        register(builtin.PPO())
    assert (got.episodes_done == 30).all()
    for a, b in zip(leaves((got.returns, got.end_steps, got.metrics, got.params)),
                    leaves((want.returns, want.end_steps, want.metrics, want.params))):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    assert np.isfinite(got.metrics["losses/policy_loss"]).any()
