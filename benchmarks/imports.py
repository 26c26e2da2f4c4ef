"""What an ``rlsweep`` process pays to import its stack, with and without Python's bytecode
caches (the Makefile lets Python write them, ``unexport PYTHONDONTWRITEBYTECODE``).

    python benchmarks/imports.py [--rounds 3]

Each round starts three fresh processes that import what a training process imports
(JAX, Flax, Optax, SciPy's stats, gymnax, Optuna and ``rlsweep.experiment``), each with
``PYTHONPYCACHEPREFIX`` a folder of its own, so that no cached bytecode of an earlier
process is read:

- *from source*: ``PYTHONDONTWRITEBYTECODE=1`` and an empty folder, as every process runs
  where the environment sets it and the installer wrote no bytecode;
- *writing*: a new empty folder, the variable unset: the first process, which compiles
  the modules and writes their bytecode;
- *cached*: the folder the writing process filled: every later process.

Prints the wall seconds of each round side by side, and the medians' ratios. Then, in
fresh processes reading the cached bytecode that have imported JAX, Flax, Optax and
Gymnasium, the seconds of gymnax's import as such (``import gymnax``: its Pong and Catch
modules import seaborn, SciPy's stats, pandas and pyplot) and as rlsweep imports it
(``envs.jax_envs._gymnax``: those deferred to their first use), alternated.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

CODE = "import jax, flax, optax, scipy.stats, gymnax, optuna, rlsweep.experiment"
GYMNAX = {
    "import gymnax": "import gymnax",
    "rlsweep's _gymnax()": "from rlsweep.envs.jax_envs import _gymnax; _gymnax()",
}


def _env(prefix: str, write: bool) -> dict:
    """This environment with bytecode read from ``prefix``, written there if ``write``."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = prefix
    if not write:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def timed(prefix: str, write: bool) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", CODE], env=_env(prefix, write), check=True)
    return time.perf_counter() - t0


def gymnax_seconds(prefix: str, how: str) -> float:
    """Seconds of ``how`` (an entry of ``GYMNAX``) in a fresh process, its stack imported."""
    code = ("import time, jax, flax.linen, optax, gymnasium\n"
            f"t0 = time.perf_counter()\n{GYMNAX[how]}\nprint(time.perf_counter() - t0)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], env=_env(prefix, False), check=True,
                         capture_output=True, text=True)  # fmt: skip
    return float(out.stdout.split()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    rows: dict[str, list[float]] = {"from source": [], "writing": [], "cached": []}
    for _ in range(args.rounds):
        with tempfile.TemporaryDirectory() as empty, tempfile.TemporaryDirectory() as cache:
            rows["from source"].append(timed(empty, write=False))
            rows["writing"].append(timed(cache, write=True))
            rows["cached"].append(timed(cache, write=False))
    base = statistics.median(rows["from source"])
    print("| process | seconds, round by round | median / from source |")
    print("|---|---|---:|")
    for name, xs in rows.items():
        cells = ", ".join(f"{x:.2f}" for x in xs)
        print(f"| {name} | {cells} | {statistics.median(xs) / base:.2f}x |")
    with tempfile.TemporaryDirectory() as cache:
        timed(cache, write=True)  # the bytecode every process below reads
        ways: dict[str, list[float]] = {how: [] for how in GYMNAX}
        for _ in range(args.rounds):
            for how in ways:
                ways[how].append(gymnax_seconds(cache, how))
    first = statistics.median(next(iter(ways.values())))
    print("\n| gymnax, the stack imported | seconds, round by round | median / import gymnax |")
    print("|---|---|---:|")
    for how, xs in ways.items():
        cells = ", ".join(f"{x:.2f}" for x in xs)
        print(f"| {how} | {cells} | {statistics.median(xs) / first:.2f}x |")


if __name__ == "__main__":
    main()
