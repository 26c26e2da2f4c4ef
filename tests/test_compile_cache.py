"""The persistent compilation cache: a second process loads the program instead of
compiling it, trains bit for bit the same, and the cache can be moved or turned off."""

import json
import os
import subprocess
import sys

import pytest

CHILD = r"""
import json, sys
import jax
hits = []
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(event) if event.endswith("cache_hits") else None
)
import numpy as np
import rlsweep
from rlsweep import make_config
from rlsweep import compile_cache

if sys.argv[1:] == ["--enable-only"]:  # what training would turn on, without training
    print(json.dumps({"enabled": compile_cache.enable(),
                      "dir": jax.config.jax_compilation_cache_dir}))
    sys.exit(0)
cfg = make_config("dqn", env="CartPole-v1", episodes=6, seeds=2, hidden_dim=32,
                  batch_size=16, eval_episodes=0)
res = rlsweep.train(cfg, evaluate=False)
print(json.dumps({
    "dir": jax.config.jax_compilation_cache_dir,
    "hits": len(hits),
    "returns": np.asarray(res.returns).tolist(),
    "metrics": {k: repr(np.asarray(v).tolist()) for k, v in res.metrics.items()},
}))
"""


def _child(env: dict, *args: str) -> dict:
    run = subprocess.run(
        [sys.executable, "-c", CHILD, *args],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.xdist_group("subprocess-heavy")
def test_a_second_process_loads_the_program_and_trains_the_same(tmp_path):
    cache = tmp_path / "xla"
    first = _child({"RLSWEEP_COMPILE_CACHE": str(cache)})
    entries = sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache"))
    assert first["dir"] == str(cache) and first["hits"] == 0
    assert any(name.startswith("jit_chunk") for name in entries)

    second = _child({"RLSWEEP_COMPILE_CACHE": str(cache)})
    assert second["hits"] >= 1  # the chunk program came from disk
    assert sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache")) == entries
    assert second["returns"] == first["returns"] and second["metrics"] == first["metrics"]
    assert first["metrics"]  # the losses are compared too

    # turned off, nothing is cached (a fresh compile, as ``first`` was, trains the same)
    off = _child({"RLSWEEP_COMPILE_CACHE": "0", "XDG_CACHE_HOME": str(tmp_path / "home")},
                 "--enable-only")  # fmt: skip
    assert off["enabled"] is None and off["dir"] in (None, "")
    assert not (tmp_path / "home" / "rlsweep").exists()  # (matplotlib may cache there)


def test_importing_the_engine_leaves_jax_configuration_alone(tmp_path):
    """Only training turns the cache on; importing the engine changes nothing global."""
    code = (
        "import jax, rlsweep.engine.population, rlsweep.engine.host, rlsweep.experiment\n"
        "print(repr(jax.config.jax_compilation_cache_dir))"
    )
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    env.pop("RLSWEEP_COMPILE_CACHE", None)
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() in ("None", "''")
    assert not (tmp_path / "rlsweep").exists()
