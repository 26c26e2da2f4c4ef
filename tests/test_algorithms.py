"""The algorithm contract: the registry, and a user's algorithm from a module outside the
package (examples/hill_climb.py) trained through both engines like any run."""

import importlib
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run_cli
from test_checkpoint import train_in_pieces

import rlsweep
from rlsweep import tune
from rlsweep.algos.base import Algorithm, Step, algorithm_names, from_dict, make_config, register
from rlsweep.config import ConfigError
from rlsweep.engine.population import member_key
from rlsweep.engine.programs import _keys
from rlsweep.engine.step import step_keys
from rlsweep.envs.jax_envs import make_jax_env
from rlsweep.experiment import load_run, train_together

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


@pytest.fixture
def hill(monkeypatch):
    """The example module, imported as a user's module is: from a folder on sys.path."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    return importlib.import_module("hill_climb")


def small(**kw):
    args = dict(env="CartPole-v1", episodes=40, seeds=3, eval_episodes=0)
    return make_config("hill-climb", **{**args, **kw})


def test_the_builtin_agents_are_registered_and_unknown_names_get_one_line():
    assert algorithm_names()[:2] == ["dqn", "reinforce"]
    with pytest.raises(ConfigError, match=r"algo='dqm' is not allowed.*did you mean 'dqn'"):
        make_config("dqm")
    with pytest.raises(ConfigError, match="cannot be imported"):
        from_dict({"algo": "dqn", "algo_modules": ["no_such_module_here"]})


def test_register_refuses_what_is_not_an_algorithm(hill):
    class Nameless(Algorithm):
        config = hill.HillClimbConfig

    with pytest.raises(ConfigError, match="has no name"):
        register(Nameless())

    class Mismatched(Algorithm):
        name = "other-name"
        config = hill.HillClimbConfig

    with pytest.raises(ConfigError, match="config class says algo='hill-climb'"):
        register(Mismatched())
    with pytest.raises(ConfigError, match="not an rlsweep Algorithm"):
        register(object())

    # an engine hint set where the engine would never read it is refused, not ignored
    with pytest.raises(TypeError, match=r"learns_together belong in hints = EngineHints"):

        class Stray(Algorithm):
            learns_together = True


def test_a_users_config_is_declared_once_validated_and_recorded(hill):
    cfg = small(noise=0.2)
    assert cfg.algo_modules == ("hill_climb",)  # recorded: the run folder reloads
    # a config built from its class directly records it at its first replace
    direct = type(cfg)(noise=0.2)
    assert direct.algo_modules == () and direct.replace(seeds=2).algo_modules == ("hill_climb",)
    static = cfg.algorithm.static(cfg, 4, 2)
    assert (static.obs_dim, static.n_actions, static.hidden_dim) == (4, 2, 128)
    hp = cfg.algorithm.hyper(cfg)
    assert set(hp) == {"gamma", "noise", "scale"} and hp["noise"].dtype == jnp.float32
    with pytest.raises(ConfigError, match=r"noise=-1.0 is out of range; must be > 0.0"):
        small(noise=-1.0)
    assert [p.name for p in tune.search_space(cfg)] == ["noise"]


def _plain_loop(algo, cfg, seed):
    """One member trained by a Python loop over the algorithm's functions and the JAX
    environment, with the engine's keys: what the fused engine must compute."""
    env = make_jax_env(cfg.env)
    static = algo.static(cfg, env.obs_dim, env.n_actions)
    hp = algo.hyper(cfg)
    k_params, k_step, k_reset = _keys(member_key(seed))
    agent = algo.init(static, k_params, hp)
    obs, state = env.reset(jax.random.fold_in(k_reset, 0))
    act = jax.jit(lambda a, o, k: algo.act(static, a, o, k, hp))
    observe = jax.jit(lambda a, s: algo.observe(static, a, s, hp))
    learn = jax.jit(lambda a, k: algo.learn(static, a, k, hp))
    due = jax.jit(lambda a: algo.learn_due(static, a, hp))
    step_fn = jax.jit(env.step)
    returns, best, t, ep_ret, ep_len = [], [], 0, 0.0, 0
    while len(returns) < cfg.episodes:
        k_act, k_env, k_learn = step_keys(k_step, t)
        a = act(agent, obs, k_act)
        nxt, state, r, term = step_fn(k_env, state, a)
        ep_len += 1
        done = bool(term) or ep_len >= cfg.max_steps
        agent = observe(agent, Step(obs, a, r, nxt, jnp.float32(term), jnp.float32(done)))
        metric = np.nan
        if bool(due(agent)):
            agent, m = learn(agent, k_learn)
            metric = float(m["charts/best_return"])
        ep_ret += float(r)
        t += 1
        obs = nxt
        if done:
            returns.append(ep_ret)
            best.append(metric)
            ep_ret, ep_len = 0.0, 0
            obs, state = env.reset(jax.random.fold_in(k_reset, len(returns)))
    return np.array(returns), np.array(best)


def test_the_fused_engine_computes_what_a_plain_loop_of_the_functions_computes(hill):
    cfg = small(episodes=15, seeds=2, max_steps=100)
    (run,) = train_together([cfg], evaluate=False)
    for i, seed in enumerate(run.seeds):
        returns, best = _plain_loop(cfg.algorithm, cfg, seed)
        np.testing.assert_array_equal(run.returns[i], returns)
        np.testing.assert_array_equal(run.metrics["charts/best_return"][i], best)


def test_an_algorithm_registered_again_trains_as_its_new_code_says(hill):
    """A notebook's edited agent registered again under its name: the compiled-program
    cache must not hand back the old agent's program of the same shapes."""
    cfg = small(episodes=6, seeds=2, max_steps=50)
    (before,) = train_together([cfg], evaluate=False)

    class Lazy(type(cfg.algorithm)):  # same config, same shapes: never moves its weights
        def learn_due(self, static, agent, hp):
            return jnp.bool_(False)

    old = cfg.algorithm
    try:
        register(Lazy())
        (after,) = train_together([cfg], evaluate=False)
    finally:
        register(old)
    best = after.metrics["charts/best_return"]
    assert np.isnan(best).all()  # no learn ran, so no metric: the new code's behaviour
    assert np.isfinite(before.metrics["charts/best_return"]).all()
    (again,) = train_together([cfg], evaluate=False)  # the old agent is back, as it was
    np.testing.assert_array_equal(again.returns, before.returns)


@pytest.mark.parametrize("backend", ["fused", "host"])
def test_a_users_algorithm_learns_through_either_engine_and_saves_a_run(hill, backend, tmp_path):
    cfg = small(backend=backend, episodes=60, eval_episodes=3, max_steps=200)
    run = rlsweep.train(cfg)
    assert run.returns.shape == (3, 60) and run.complete
    best = run.metrics["charts/best_return"]
    assert (np.diff(best, axis=1) >= 0).all()  # the kept weights never get worse
    # the hill climber finds good weights on CartPole within 60 episodes
    assert best[:, -1].min() >= 150 and best[:, -1].max() > best[:, 0].max()
    if backend == "fused":  # a program per member on a CPU: a finished one computes nothing
        program = run.summary["program"]
        assert program["shards"] == 3
        assert program["efficiency"]["population_efficiency"] == 1.0
    rlsweep.save_run(run, tmp_path / "run")
    back = load_run(tmp_path / "run")
    np.testing.assert_array_equal(back.returns, run.returns)
    policy = back.policy(seed=run.seeds[0])
    obs = np.array([0.01, 0.2, -0.03, -0.3], np.float32)
    w = np.asarray(back.params[0])
    assert policy(obs) == int(np.argmax(obs @ w))


@pytest.mark.parametrize("backend", ["fused", "host"])
def test_checkpoints_of_a_users_algorithm_resume_exactly(hill, backend, tmp_path):
    cfg = small(backend=backend, episodes=30)
    (whole,) = train_together([cfg], evaluate=False, chunk_seconds=0.02)
    # the host engine checkpoints where its members stand,
    # so a piece advances by its two chunks only: longer chunks keep the pieces few. The
    # fused pieces are one chunk each: with two, a faster engine finished the run in two
    # pieces (5 or 6 with one, here)
    seconds, chunks = (0.02, 1) if backend == "fused" else (0.2, 2)
    run, pieces = train_in_pieces(cfg, tmp_path / "ckpt", chunk_seconds=seconds, chunks=chunks)
    assert pieces >= 3
    np.testing.assert_array_equal(run.returns, whole.returns)
    np.testing.assert_array_equal(run.metrics["charts/best_return"],
                                  whole.metrics["charts/best_return"])  # fmt: skip


def test_cli_trains_a_users_algorithm_and_the_run_folder_evaluates_without_the_option(
    tmp_path,
):
    (tmp_path / "hill_climb.py").write_text((EXAMPLES / "hill_climb.py").read_text())
    out = run_cli(
        tmp_path,
        *[
            "train",
            "--algo-module",
            "hill_climb",
            "--algo",
            "hill-climb",
            "--episodes",
            "20",
            "--seeds",
            "2",
        ],
        *["--eval-episodes", "2", "--quiet", "--noise", "0.3", "--out", "runs/hc"],
    )
    assert out.returncode == 0, out.stderr
    assert (
        'algo_modules = [\n    "hill_climb",\n]' in (tmp_path / "runs/hc/config.toml").read_text()
    )
    ev = run_cli(tmp_path, *["eval", "runs/hc", "--episodes", "2"])
    assert ev.returncode == 0, ev.stderr
    assert re.search(r"all seeds: [\d.]+ ± [\d.]+", ev.stdout)
    bad = run_cli(
        tmp_path, *["train", "--algo-module", "hill_climb", "--algo", "hill-climb", "--noise", "-2"]
    )
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0
    assert "noise=-2.0 is out of range" in bad.stderr


def test_the_guide_shows_the_example_module_as_it_is():
    guide = (ROOT / "docs" / "adding-an-algorithm.md").read_text()
    code = re.search(r"```python\n(.*?)```", guide, re.S).group(1)
    assert code == (EXAMPLES / "hill_climb.py").read_text()
    assert len(code.splitlines()) < 100
