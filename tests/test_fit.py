"""A population too large for memory trains as programs that fit, one after another
(``experiment._train_in_parts``), with the runs one program of them all gives."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from rlsweep import make_config
from rlsweep.config import ConfigError
from rlsweep.engine import population as P
from rlsweep.experiment import train_together

CFG = dict(env="CartPole-v1", episodes=6, hidden_dim=16, batch_size=8, eval_episodes=0)


def _member_bytes(cfg) -> tuple[int, int]:
    """One member's carry and hyperparameters, and its chunk program's temporaries."""
    pop = P.make_population([cfg.replace(seeds=1)], [0])
    part = pop.parts[0]
    carry = P.tree_bytes(part.carry_spec()) + P.tree_bytes(part.hp)
    part.compile(part.carry_spec())
    return carry, part.temp_bytes()


def _same(a, b) -> None:
    assert a.seeds == b.seeds
    np.testing.assert_array_equal(a.returns, b.returns)
    np.testing.assert_array_equal(a.lengths, b.lengths)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(x, y)


def test_a_population_too_large_trains_in_parts_and_resumes_at_its_part(tmp_path, monkeypatch):
    configs = [make_config("dqn", seeds=3, **CFG), make_config("dqn", seeds=2, lr=2e-3, **CFG)]
    whole = train_together(configs)
    carry, temp = _member_bytes(configs[0])
    assert carry > 0 and temp > 0
    free = int(2.5 * (carry + temp))  # room for two members with their temporaries
    monkeypatch.setattr(P, "available_bytes", lambda: (free, "a test"))
    logs: list[str] = []
    ckpt = tmp_path / "c"
    part1 = tmp_path / "c.part1.runs"
    stopped = train_together(configs, log=logs.append, checkpoint=ckpt,
                             should_stop=lambda: part1.is_dir())  # fmt: skip
    # the first split counts the carry alone (before anything compiles); a part that does
    # not fit with its programs' temporaries splits again
    first = free // carry
    assert logs[0] == (
        f"5 members need {5 * carry / 1e6:.2f} MB ({carry / 1e6:.2f} MB each), more than the "
        f"{free / 1e6:.2f} MB free on a test: training them as {-(-5 // first)} programs of at "
        f"most {first} members, one after another"
    ), logs
    if first > 2:
        assert any("at most 2 members" in line for line in logs[1:]), logs
    assert not any(r.complete for r in stopped)
    assert [len(r.seeds) for r in stopped] == [min(3, first), max(0, first - 3)]
    assert part1.is_dir()
    logs.clear()
    parts = train_together(configs, log=logs.append, checkpoint=ckpt)
    assert all(r.complete for r in parts)
    assert not list(tmp_path.iterdir())  # the parts' checkpoints and runs are gone
    for a, b in zip(whole, parts):
        _same(a, b)
        assert b.summary["program"]["programs"] == -(-5 // first)
        assert b.summary["program"]["members"] == 5
        assert [row["seed"] for row in b.summary["per_seed"]] == a.seeds
        assert b.summary["mean_return_last6"] == pytest.approx(a.summary["mean_return_last6"])


def test_a_population_whose_temporaries_do_not_fit_splits_once_they_are_compiled(monkeypatch):
    """The carry fits, its chunk programs' temporaries (known once they compile) do not:
    the population splits then, counting both."""
    configs = [make_config("dqn", seeds=5, **CFG)]
    whole = train_together(configs)
    carry, temp = _member_bytes(configs[0])
    free = 5 * carry + 2 * temp
    monkeypatch.setattr(P, "available_bytes", lambda: (free, "a test"))
    logs: list[str] = []
    parts = train_together(configs, log=logs.append)
    fit = free // (carry + temp)
    assert fit < 5
    assert logs == [
        f"5 members need {5 * (carry + temp) / 1e6:.2f} MB ({(carry + temp) / 1e6:.2f} MB "
        f"each), more than the {free / 1e6:.2f} MB free on a test: training them as "
        f"{-(-5 // fit)} programs of at most {fit} members, one after another"
    ]
    _same(whole[0], parts[0])
    assert parts[0].complete


def test_one_member_that_does_not_fit_is_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(P, "available_bytes", lambda: (1000, "a test"))
    with pytest.raises(ConfigError, match=r"more than the 0\.00 MB free on a test: one member "
                       "does not fit"):  # fmt: skip
        train_together([make_config("dqn", seeds=2, **CFG)])
