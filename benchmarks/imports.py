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

Prints the wall seconds of each round side by side, and the medians' ratios.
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


def timed(prefix: str, write: bool) -> float:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = prefix
    if not write:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", CODE], env=env, check=True)
    return time.perf_counter() - t0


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


if __name__ == "__main__":
    main()
