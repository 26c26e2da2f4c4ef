"""The host engine's compiled calls (``engine.host_step.host_functions``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.engine.host_step import ChangedLeaves


def test_changed_leaves_returns_only_what_a_call_changes_and_keeps_the_rest_usable():
    def fn(agents, x):
        return {**agents, "count": agents["count"] + x}, agents["w"].sum() * x

    agents = {"w": jnp.arange(6.0).reshape(2, 3), "count": jnp.zeros(2), "b": jnp.ones(4)}
    w, b = agents["w"], agents["b"]
    call = ChangedLeaves(fn)
    _, changed, _, moved, kept = call._split(agents, (jnp.float32(2.0),))
    assert changed == (False, True, False)  # leaves in key order: b, count, w
    assert len(moved) == 1 and len(kept) == 2
    ref, ref_total = jax.jit(fn)({k: jnp.array(v) for k, v in agents.items()}, 2.0)
    out, total = call(agents, jnp.float32(2.0))
    assert agents["count"].is_deleted()  # the leaf it changed was donated, and replaced
    np.testing.assert_array_equal(out["count"], ref["count"])
    assert float(total) == float(ref_total) == 30.0
    # the leaves it left alone are the very arrays passed in, still readable (not donated)
    assert out["w"] is w and out["b"] is b
    np.testing.assert_array_equal(w, np.arange(6.0).reshape(2, 3))
    out2, _ = call(out, jnp.float32(1.0))
    np.testing.assert_array_equal(out2["count"], [3.0, 3.0])
    assert len(call._compiled) == 1  # one trace per agent structure


def test_a_host_step_computes_the_same_in_one_call_or_two():
    """``cycle`` (observe, learn, act in one call) and ``observe_act`` then ``learn_act``
    where due: the host picks by the steps before; forcing either gives the same run."""
    from rlsweep import make_config
    from rlsweep.engine.host import HostPopulation

    # the shapes of test_checkpoint.py's host learner: one compile serves both tests
    cfg = make_config(
        "dqn", env="CartPole-v1", backend="host", hidden_dim=32, batch_size=16,
        buffer_size=2000, episodes=8, seeds=3, eval_episodes=0,
    )  # fmt: skip

    class Forced(HostPopulation):
        one_call: bool

        def _step(self, state):
            state.learn_streak = 2 if self.one_call else 0
            super()._step(state)

    runs = [HostPopulation([cfg] * 3, [0, 1, 2]).run()]
    for one_call in (True, False):
        pop = Forced([cfg] * 3, [0, 1, 2])
        pop.one_call = one_call
        runs.append(pop.run())
    for res in runs[1:]:
        np.testing.assert_array_equal(res.returns, runs[0].returns)
        np.testing.assert_array_equal(res.end_steps, runs[0].end_steps)
        for k, v in runs[0].metrics.items():
            np.testing.assert_array_equal(res.metrics[k], v)
        for a, b in zip(jax.tree.leaves(res.params), jax.tree.leaves(runs[0].params)):
            np.testing.assert_array_equal(a, b)
    assert np.isfinite(runs[0].metrics["losses/td_loss"][:, -1]).all()  # it learned


def test_a_checkpoint_of_the_retired_reinforce_host_step_is_refused_in_one_line():
    """REINFORCE's own host step (before 2026-12-17) drained its members and saved the
    environments' generators (``env_rng``); the generic cycle replays episodes instead,
    so such a checkpoint gets a one-line error that says what to do, not a traceback."""
    import pytest

    from rlsweep import make_config
    from rlsweep.engine.checkpoint import CheckpointError
    from rlsweep.engine.host import HostPopulation

    cfg = make_config("reinforce", env="CartPole-v1", backend="host", hidden_dim=8, episodes=2)
    pop = HostPopulation([cfg], [0])
    for saved, says in (({"env_rng": "[]"}, "an earlier rlsweep's"), ({}, "not a host")):
        with pytest.raises(CheckpointError, match=says) as err:
            pop.load_state_dict({"state": {}, "steps": 0, **saved})
        assert "\n" not in str(err.value) and "--fresh" in str(err.value)
