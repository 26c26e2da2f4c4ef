"""One population over two processes (``engine.distributed``, JAX's CPU collectives
through Gloo): ``rlsweep train --coordinator ... --processes 2 --process-id I`` in two
local processes trains the runs one process trains, and only the first writes."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
from helpers import cli

from rlsweep.run_folder import load_run

SMALL = ["--env", "CartPole-v1", "--seeds", "3", "--episodes", "15", "--hidden-dim", "16",
         "--eval-episodes", "0", "--quiet", "--checkpoint-every", "0"]  # fmt: skip
ARGS = {
    "dqn": ["--algo", "dqn", "--batch-size", "8", "--buffer-size", "500"],
    "reinforce": ["--algo", "reinforce", "--baseline", "td0"],
    "ppo": ["--algo", "ppo"],
    "sac": ["--algo", "sac", "--env", "Pendulum-v1", "--max-steps", "50", "--batch-size", "8"],
}

# the same run in one process, its members vmapped in one program as the two processes'
ALONE = """
import sys
from rlsweep.cli import main
from rlsweep.engine.options import EngineOptions, engine_options
with engine_options(EngineOptions(unroll=False, shards=1)):
    sys.exit(main(sys.argv[1:]))
"""


def _two_processes(args: list[str], outs, port: int) -> list[subprocess.Popen]:
    """``rlsweep train ARGS`` as processes 0 and 1 of one population, writing to
    ``outs[0]`` and ``outs[1]``."""
    return [
        subprocess.Popen(
            cli(
                "train",
                *args,
                "--out",
                str(out),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--processes",
                "2",
                "--process-id",
                str(i),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )  # fmt: skip
        for i, out in enumerate(outs)
    ]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # two processes compiling side by side: a minute each on 2 cores
@pytest.mark.parametrize("algo", ["dqn", "reinforce", "ppo", "sac"])
def test_two_processes_train_the_runs_one_process_trains(tmp_path, algo):
    args = [*ARGS[algo], *(SMALL[2:] if algo == "sac" else SMALL)]  # SAC: its own task
    port = _port()
    procs = _two_processes(args, [tmp_path / f"out{i}" for i in range(2)], port)
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert not (tmp_path / "out1").exists()  # only the first process writes
    two = load_run(tmp_path / "out0")
    assert two.summary["program"]["engine_path"]["devices"] == 2
    p = subprocess.run([sys.executable, "-c", ALONE, "train", *args, "--out", str(tmp_path / "one")],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    one = load_run(tmp_path / "one")
    assert one.summary["program"]["engine_path"]["devices"] == 1
    assert two.seeds == one.seeds == [0, 1, 2]
    np.testing.assert_array_equal(two.returns, one.returns)
    np.testing.assert_array_equal(two.lengths, one.lengths)
    for x, y in zip(jax.tree.leaves(two.params), jax.tree.leaves(one.params)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-6)
    # both processes hold the whole results: they print the same summary
    lines = [[s for s in out.splitlines() if s.startswith("  mean return")] for out in outs]
    assert lines[0] == lines[1] and lines[0], outs
    assert json.loads((tmp_path / "out0" / "summary.json").read_text())["complete"]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--processes", "2"], "--coordinator, --processes and --process-id go together"),
        (["--coordinator", "127.0.0.1:1", "--processes", "2", "--process-id", "2"],
         "--process-id 2 is out of range for --processes 2"),
        (["--distributed"], "--distributed: JAX found no SLURM or Open MPI job to join ("),
        (["--distributed", "--devices", "1"], "--devices with --distributed: the population"),
    ],
)  # fmt: skip
def test_bad_distributed_flags_are_one_line(tmp_path, flags, message):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_"))}
    p = subprocess.run(cli("train", *ARGS["dqn"], *SMALL, "--out", "out", *flags), cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rlsweep: error: " + message), p.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_stop_in_one_process_stops_both_at_one_chunk_and_they_resume(tmp_path):
    """Ctrl-C in the second process only: both stop at the same chunk, the first writes the
    checkpoint, and both resumed finish the run one process trains without a stop."""
    import signal
    import time

    args = [*ARGS["dqn"], *SMALL[:-1], "0.5"]  # a checkpoint every half second
    args[args.index("--episodes") + 1] = "40"
    out = tmp_path / "out"

    procs = _two_processes(args, [out, out], _port())
    deadline = time.monotonic() + 240
    while not (out / "checkpoint").is_file():
        assert time.monotonic() < deadline and procs[0].poll() is None, procs[0].communicate()
        time.sleep(0.05)
    procs[1].send_signal(signal.SIGINT)
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [130, 130], outs
    assert (out / "checkpoint").is_file()
    procs = _two_processes(args, [out, out], _port())
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert all("resumed from checkpoint" in o for o in outs), outs
    p = subprocess.run([sys.executable, "-c", ALONE, "train", *args, "--out", str(tmp_path / "one")],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    two, one = load_run(out), load_run(tmp_path / "one")
    np.testing.assert_array_equal(two.returns, one.returns)
    np.testing.assert_array_equal(two.lengths, one.lengths)
