"""Shared pieces of the peer benchmark: the workloads' hyperparameters, the JSON-line
protocol between the runner and its tool processes, and the process pool that runs the
per-seed tools (PyTorch reference, Stable-Baselines3) a few at a time.

Imports only the standard library, so ``run.py`` never pays for torch or JAX itself.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent

# Workload A: the rlsweep preset cartpole-dqn-mean.toml.
DQN = dict(
    hidden_dim=256,
    batch_size=64,
    lr=0.003181,
    gamma=0.99,
    buffer_size=10_000,
    epsilon_start=1.0,
    epsilon_min=0.01,
    epsilon_decay=0.9962,
    target_update=10,
)
# Workload B: the rlsweep preset cartpole-reinforce-td0.toml.
REINFORCE = dict(hidden_dim=128, lr_policy=0.00228, lr_value=0.002119, gamma=0.99)
# Workload C: rlsweep's PPO defaults (rl-baselines3-zoo's CartPole-v1 settings), the
# learning rate annealed linearly to 0 over the run, the clip range constant.
PPO = dict(
    hidden_dim=64,
    num_envs=8,
    num_steps=32,
    num_minibatches=1,
    update_epochs=20,
    lr=1e-3,
    gamma=0.98,
    gae_lambda=0.8,
    clip_coef=0.2,
    ent_coef=0.0,
    vf_coef=0.5,
    max_grad_norm=0.5,
)
# PPO on Pendulum-v1 (continuous actions): the settings docs/guide.md gives for it
PPO_PENDULUM = dict(
    PPO, gamma=0.9, gae_lambda=0.95, num_envs=4, num_steps=256, update_epochs=10,
    num_minibatches=8,
)  # fmt: skip
MAX_STEPS = 500  # CartPole-v1's time limit (truncation, not termination)
# each task's own time limit (gymnax's), which every tool's episodes run to
TIME_LIMITS = {"CartPole-v1": 500, "Breakout-MinAtar": 1000, "Pendulum-v1": 200}


def ppo_settings(env_id: str) -> dict:
    """PPO's hyperparameters on ``env_id``: workload C's, Pendulum-v1's own."""
    return PPO_PENDULUM if env_id == "Pendulum-v1" else PPO


LAST_N = 20  # the "last-20 return" column


def epsilon_decay_steps() -> int:
    """Gradient updates that ``epsilon_start * decay**n`` takes to reach ``epsilon_min``
    (1210 for 0.9962): the length of the linear schedules given to SB3 and rejax."""
    d = DQN
    return math.ceil(math.log(d["epsilon_min"] / d["epsilon_start"]) / math.log(d["epsilon_decay"]))


def last_mean(returns, n: int = LAST_N) -> float | None:
    """Mean of the last ``n`` finished episodes' returns (None when none finished)."""
    r = [float(x) for x in returns][-n:]
    return sum(r) / len(r) if r else None


def emit(row: dict) -> None:
    """A tool process's result: one JSON line, prefixed so stray prints do not confuse it."""
    print("@@RESULT " + json.dumps(row), flush=True)


def emit_seed(seed: int, steps: int, returns, wall: float, t_start: float, threads: int) -> None:
    """The result line of one PyTorch/SB3 seed process."""
    emit(
        dict(
            seed=seed,
            steps=steps,
            episodes=len(returns),
            wall_s=wall,
            t_start=t_start,
            t_end=time.time(),
            last20=last_mean(returns),
            threads=threads,
        )
    )


def seed_process_args(default_steps: int):
    """The options of a one-seed PyTorch/SB3 process: ``--seed``, ``--steps``,
    ``--threads`` (torch threads; 0: torch's default, applied here)."""
    import argparse

    import torch

    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=default_steps)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    return args


def parse_result(stdout: str) -> dict:
    for line in reversed(stdout.splitlines()):
        if line.startswith("@@RESULT "):
            return json.loads(line[len("@@RESULT ") :])
    raise RuntimeError("tool process printed no result line")


def run_tool(script: str, args: list[str], env: dict | None = None) -> dict:
    """Run one tool process (``python script args``) to completion; return its result."""
    cmd = [sys.executable, str(HERE / script), *args]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-4000:]}")
    return parse_result(p.stdout)


def run_pool(
    script: str, per_seed_args: list[list[str]], procs: int, single_threads: int = 0
) -> dict:
    """Run one process per seed, at most ``procs`` at a time (each with one torch thread
    when more than one runs; a lone process gets ``single_threads``, 0 for torch's
    default), and time the whole pool.

    Returns the seeds' results and two wall times: ``pool_s`` from the first start to the
    last exit, and ``train_s``, the time during which at least one process was training
    (the union of the processes' training intervals): process start-up and imports are
    left out of it, as they are for the single-process tools.
    """
    concurrent = min(procs, len(per_seed_args)) > 1
    env = dict(os.environ)
    if concurrent:
        env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    extra = ["--threads", "1" if concurrent else str(single_threads)]
    pending = [[sys.executable, str(HERE / script), *a, *extra] for a in per_seed_args]
    running: list[tuple[list[str], subprocess.Popen]] = []
    results = []
    t0 = time.time()
    while pending or running:
        while pending and len(running) < max(1, procs):
            cmd = pending.pop(0)
            running.append(
                (cmd, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE))
            )
        cmd, p = running.pop(0)  # wait for the oldest (they take about equally long)
        out, err = p.communicate()
        if p.returncode != 0:
            for _, q in running:
                q.kill()
            raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{err.decode()[-4000:]}")
        results.append(parse_result(out.decode()))
    pool_s = time.time() - t0
    spans = sorted((r["t_start"], r["t_end"]) for r in results)
    train_s, cur_a, cur_b = 0.0, *spans[0]
    for a, b in spans[1:]:
        if a > cur_b:
            train_s += cur_b - cur_a
            cur_a, cur_b = a, b
        else:
            cur_b = max(cur_b, b)
    train_s += cur_b - cur_a
    return dict(results=results, pool_s=pool_s, train_s=train_s, concurrent=concurrent)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in (
        "rlsweep",
        "jax",
        "jaxlib",
        "flax",
        "optax",
        "gymnax",
        "rejax",
        "torch",
        "stable-baselines3",
        "gymnasium",
        "numpy",
    ):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def machine() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return dict(
        cpu=cpu_name(),
        cores=os.cpu_count(),
        usable_cores=usable,
        platform=platform.platform(),
        versions=versions(),
    )
