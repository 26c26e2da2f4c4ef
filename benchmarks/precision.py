"""float32 against bfloat16 matrix products (``precision``), side by side in one run.

    python benchmarks/precision.py [--rows report-largest dqn-h256 reinforce ppo]
        [--rounds 6] [--seconds 6]
    python benchmarks/precision.py --hlo     # fingerprints of the float32 programs

Rows (the fused engine, as ``rlsweep train`` builds it):

- ``report-largest``: the report's largest program, Acrobot-v1 DQN at hidden 512, batch
  128, 10 members (the mean and max presets' 5 seeds each);
- ``dqn-h256``: CartPole-v1 DQN at hidden 256, batch 64, 5 members;
- ``reinforce``: CartPole-v1 REINFORCE + TD(0), 5 members (latency-bound: no gain
  expected);
- ``ppo``: CartPole-v1 PPO (its defaults), 5 members.

Each row builds both programs, warms them, then alternates timed chunks of one and the
other (``--rounds`` each, about ``--seconds / rounds`` a chunk), so that both see the same
machine; it prints the median env steps/s of each and their ratio.

``--hlo`` prints, for each row, a SHA-256 of the float32 program's optimised HLO (XLA's
compiled text). Run it at two commits (``PYTHONPATH=<worktree>/src``): equal fingerprints
mean the float32 program XLA runs is the same one, instruction for instruction, so the
float32 path cannot have become slower.

Run nothing else meanwhile: the machine's two cores are the measurement.
"""

from __future__ import annotations

import argparse
import hashlib
import platform
import re
import time
from pathlib import Path

import jax
import numpy as np

from rlsweep import from_dict, make_config
from rlsweep.engine.population import make_population
from rlsweep.presets import load_preset

ROWS = ("report-largest", "dqn-h256", "reinforce", "ppo")


def configs(row: str, precision: str) -> list:
    extra = {} if precision == "fp32" else {"precision": precision}
    if row == "report-largest":
        return [
            from_dict({**load_preset(f"acrobot-dqn-{a}"), "eval_episodes": 0, **extra})
            for a in ("mean", "max")
            for _ in range(5)
        ]
    if row == "dqn-h256":
        return [from_dict({**load_preset("cartpole-dqn-mean"), "eval_episodes": 0, **extra})] * 5
    if row == "reinforce":
        preset = load_preset("cartpole-reinforce-td0")
        return [from_dict({**preset, "eval_episodes": 0, **extra})] * 5
    return [make_config("ppo", eval_episodes=0, **extra)] * 5


WARM = {"report-largest": 300, "dqn-h256": 200, "reinforce": 5, "ppo": 64}


def build(row: str, precision: str):
    cfgs = [c.replace(episodes=100_000) for c in configs(row, precision)]  # never finish
    seeds = [i % 5 for i in range(len(cfgs))]  # the report's seeds 0-4 (of each preset)
    pop = make_population(cfgs, seeds)
    carry = pop.init()
    pop.compile(carry)
    carry = jax.block_until_ready(pop.advance(carry, WARM[row]))
    return pop, carry


def fingerprints(pop) -> list[str]:
    out = []
    for part in getattr(pop, "parts", [pop]):
        # the instructions only: not the tables of source files and stack frames (the
        # checkout's path is in them), nor each instruction's metadata and frame id
        text = re.sub(r"metadata=\{[^}]*\}|, stack_frame_id=\d+", "", part._chunk.as_text())
        keep = [ln for ln in text.splitlines() if re.match(r"\s*(ROOT )?%?[\w.-]+ = ", ln)]
        out.append(hashlib.sha256("\n".join(keep).encode()).hexdigest()[:16])
    return out


def steps(pop, carry) -> int:
    return int(np.sum(pop.view(carry, 0.0).total_steps))


def measure(row: str, rounds: int, seconds: float) -> dict:
    built = {p: build(row, p) for p in ("fp32", "bf16")}
    budget = {}
    for p, (pop, carry) in built.items():
        probe = WARM[row]
        s0, t0 = steps(pop, carry), time.perf_counter()
        carry = jax.block_until_ready(pop.advance(carry, probe))
        per = (time.perf_counter() - t0) / probe
        budget[p] = max(1, int(seconds / rounds / max(per, 1e-6)))
        if row == "ppo":
            budget[p] = -(-budget[p] // 64) * 64
        built[p] = (pop, carry)
    rates: dict[str, list[float]] = {"fp32": [], "bf16": []}
    for _ in range(rounds):
        for p in ("fp32", "bf16"):
            pop, carry = built[p]
            s0, t0 = steps(pop, carry), time.perf_counter()
            carry = jax.block_until_ready(pop.advance(carry, budget[p]))
            rates[p].append((steps(pop, carry) - s0) / (time.perf_counter() - t0))
            built[p] = (pop, carry)
    med = {p: float(np.median(r)) for p, r in rates.items()}
    return {"row": row, **med, "ratio": med["bf16"] / med["fp32"], "rates": rates}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=6.0, help="timed seconds per program")
    ap.add_argument("--hlo", action="store_true", help="fingerprint the float32 programs")
    args = ap.parse_args()
    if args.hlo:
        for row in args.rows:
            pop, _ = build(row, "fp32")
            print(f"{row}: {' '.join(fingerprints(pop))}", flush=True)
        return
    cpuinfo = Path("/proc/cpuinfo")
    flags = cpuinfo.read_text() if cpuinfo.is_file() else ""
    bf16_units = [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    print(
        f"{platform.processor() or platform.machine()}, JAX {jax.__version__} "
        f"{jax.default_backend()}; bfloat16 units: {', '.join(bf16_units) or 'none'}"
    )
    rows = []
    for row in args.rows:
        r = measure(row, args.rounds, args.seconds)
        rows.append(r)
        print(f"  {row}: fp32 {r['fp32']:,.0f}, bf16 {r['bf16']:,.0f} steps/s", flush=True)
    print("\n| program | fp32 env steps/s | bf16 env steps/s | bf16 / fp32 |")
    print("|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['row']} | {r['fp32']:,.0f} | {r['bf16']:,.0f} | {r['ratio']:.2f}x |")


if __name__ == "__main__":
    main()
