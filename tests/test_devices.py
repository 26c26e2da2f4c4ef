"""A population's members sharded over several devices (a 1-D mesh over the member axis,
``engine.population.member_mesh``), checked on 4 simulated CPU devices in a process of
their own (``devices_probe.py``): the same episodes as on one device, parameters to the
last bits of float32, and no collective but scalar all-reduces in the chunk program."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PROBE = Path(__file__).with_name("devices_probe.py")


def _probe(*args: str) -> dict:
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    done = subprocess.run([sys.executable, str(PROBE), *args], env=env, capture_output=True,
                          text=True, timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def _check(row: dict, devices: int = 4) -> None:
    assert row["devices"] == devices
    assert row["returns"] and row["lengths"] and row["end_steps"], row
    assert row["params_max_abs_diff"] < 1e-6, row  # the last bits of float32


def _check_collectives(row: dict) -> None:
    found = row["collectives"]
    # only the population-level predicates: an all-reduce of one scalar each
    assert found["all-reduce"] and all(t in ("pred[]", "s32[]") for t in found["all-reduce"])
    assert not any(found[op] for op in found if op != "all-reduce"), found


@pytest.mark.slow  # about 90 s cold: six programs in a process of four devices
def test_ppo_members_sharded_over_four_devices_train_as_on_one():
    out = _probe("ppo")
    assert out["local_devices"] == 4
    _check(out["ppo"])
    _check_collectives(out["ppo"])


@pytest.mark.slow
def test_every_algorithm_sharded_and_a_sharded_checkpoint_resumed_on_other_devices():
    out = _probe("reinforce", "dqn", "sac", "--resume", "reinforce")
    for algo in ("reinforce", "dqn", "sac"):
        _check(out[algo])
        _check_collectives(out[algo])
    resumed = out["resumed"]
    assert resumed["stopped_first"] and resumed["complete"]
    _check(resumed, devices=2)  # stopped on 4 devices, resumed on 2: the same run
    assert resumed["refused"].startswith("checkpoint: a program of 8 slots does not split "
                                         "over 3 devices")  # fmt: skip


def test_devices_on_a_cpu_or_beyond_the_machine_are_refused_in_one_line(tmp_path, capsys):
    from rlsweep.cli import main

    base = ["train", "--algo", "ppo", "--env", "CartPole-v1", "--episodes", "2", "--quiet",
            "--out", str(tmp_path / "run")]  # fmt: skip
    assert main([*base, "--devices", "2"]) == 2
    err = capsys.readouterr().err
    assert "--devices 2: on a CPU the members run as one program each" in err
    assert err.count("\n") == 1
    with pytest.raises(SystemExit):
        main([*base, "--devices", "0"])
    assert "give a positive count or 'all'" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
