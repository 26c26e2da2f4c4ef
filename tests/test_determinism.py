"""Same configuration and seeds, same machine and backend: bit-identical results, also in
a fresh process; and the run folder records what is needed to repeat it."""

import json
import subprocess

import numpy as np
import pytest
from helpers import cli

from rlsweep import from_dict
from rlsweep.config import load_toml

CASES = {
    # the fused engine (JAX port), sharded over the cores on this CPU
    "fused-dqn": ["--algo", "dqn", "--hidden-dim", "16", "--batch-size", "16", "--seeds", "3"],
    # the host engine (a Gymnasium loop around the same agent functions)
    "host-reinforce": [
        "--algo",
        "reinforce",
        "--baseline",
        "td0",
        "--env",
        "MountainCar-v0",
        "--backend",
        "host",
        "--max-steps",
        "60",
        "--hidden-dim",
        "16",
        "--seeds",
        "2",
    ],
}


def _train(args, out):
    cmd = cli("train", *args, "--episodes", "12")
    cmd += ["--eval-episodes", "2", "--quiet", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.parametrize(
    "case",
    # fused DQN reruns are compared bit for bit by test_checkpoint's SIGKILL test (slow too)
    [pytest.param(c, marks=pytest.mark.slow) if c == "fused-dqn" else c for c in CASES],
)
def test_same_config_and_seeds_give_bit_identical_runs_in_fresh_processes(case, tmp_path):
    a = _train(CASES[case], tmp_path / "a")
    b = _train(CASES[case], tmp_path / "b")
    for name in ("episodes.csv", "eval.csv", "config.toml"):
        assert (a / name).read_text() == (b / name).read_text(), name
    params = sorted(p.name for p in (a / "params").iterdir())
    assert params == sorted(p.name for p in (b / "params").iterdir()) and params
    for name in params:
        pa, pb = np.load(a / "params" / name), np.load(b / "params" / name)
        assert sorted(pa.files) == sorted(pb.files)
        for k in pa.files:
            np.testing.assert_array_equal(pa[k], pb[k])
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    # what is needed to repeat the run is recorded, and the same both times
    for key in ("config_hash", "versions", "machine"):
        assert sa[key] == sb[key], key
    assert {"jax", "jaxlib", "flax", "optax", "gymnasium"} <= set(sa["versions"])
    assert sa["machine"]["backend"] == "cpu"
    assert sa["program"]["engine"] == ("host" if case.startswith("host") else "fused")
    # which engine path produced it, and whether it promises population independence
    host = case.startswith("host")
    assert sa["program"]["engine_path"] == {
        "path": "host" if host else "fused, members written out one by one",
        "backend": "cpu",
        **({} if host else {"devices": 1}),  # the devices the fused members ran over
        "independent_of_population": not host,
    }
    cfg = from_dict(load_toml(a / "config.toml"))
    assert cfg.config_hash() == sa["config_hash"]
    # and the returns are not trivially equal: the seeds differ from one another
    rows = (a / "episodes.csv").read_text().splitlines()[1:]
    per_seed = {}
    for row in rows:
        seed, *rest = row.split(",")
        per_seed.setdefault(seed, []).append(tuple(rest))
    assert len(per_seed) >= 2 and len({tuple(v) for v in per_seed.values()}) == len(per_seed)
