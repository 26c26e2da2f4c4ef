"""The group-sequential design's error rates, power and seeds, by simulation.

    python benchmarks/sequential_calibration.py [--reps 4000] [--looks 5 10 15 20 25]
        [--futility 0.1] [--futility-from 0.5] [--gamma -2 | --obf] [--effects 0 0.5 1 1.5]

Two runs of seeds drawn from one of three outcome distributions, each scaled to mean 0
and standard deviation 1, the first shifted by the effect d: normal; lognormal (sigma 1,
the skew of returns that are mostly small with a long upper tail); and a bimodal
stuck/learner mixture (30% of seeds stuck near the bottom, the rest learning, spread
10:1). At each look the first ``n_k`` seeds of each run are tested with the report's test
(``stats.compare_means_many``, the vectorised ``compare_means``) and
``analysis.sequential.Design`` decides: decided, stopped for futility, or open.

Columns: the fraction of simulated pairs decided in the right direction (at d = 0: in
either direction, the type-I rate, with its standard error), the expected seeds per run
at the stop, and, for contrast, the same at one look with all seeds (the fixed design)
and with a 5% test at every look (peeking).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from rlsweep.analysis.sequential import DEFAULT_LOOKS, Design
from rlsweep.analysis.stats import compare_means_many


def draws(kind: str, gen: np.random.Generator, shape) -> np.ndarray:
    """Outcomes of mean 0 and standard deviation 1."""
    if kind == "normal":
        return gen.standard_normal(shape)
    if kind == "lognormal":
        x = gen.lognormal(0.0, 1.0, shape)
        mean, var = math.exp(0.5), (math.e - 1) * math.e
        return (x - mean) / math.sqrt(var)
    if kind == "bimodal":  # stuck seeds near the bottom, learners spread 10 times wider
        stuck = gen.random(shape) < 0.3
        x = np.where(stuck, -10.0 + 0.1 * gen.standard_normal(shape), gen.standard_normal(shape))
        mean = 0.3 * -10.0
        var = 0.3 * (100.0 + 0.01) + 0.7 * 1.0 - mean**2
        return (x - mean) / math.sqrt(var)
    raise ValueError(kind)


def simulate(kind: str, d: float, design: Design, reps: int, seed: int = 0) -> dict:
    """One cell: the sequential design, the fixed design and peeking on the same pairs."""
    gen = np.random.default_rng(seed)
    n = design.looks[-1]
    a, b = d + draws(kind, gen, (reps, n)), draws(kind, gen, (reps, n))
    right = 1 if d > 0 else 0  # at d = 0 either direction is an error
    state = np.zeros(reps, int)  # 0 open, 1 decided, 2 futile
    verdict = np.zeros(reps, int)
    seeds = np.full(reps, n)
    peek = np.zeros(reps, bool)
    fixed = None
    for k, n_k in enumerate(design.looks):
        p, direction = compare_means_many(a[:, :n_k], b[:, :n_k])
        peek |= (p < design.alpha) & (direction != 0) & ((direction == right) | (right == 0))
        if k == len(design.looks) - 1:
            fixed = (p < design.alpha) & (direction != 0)
            fixed &= (direction == right) | (right == 0)
        open_ = state == 0
        for i in np.flatnonzero(open_):
            v = design.decide(k, float(p[i]), int(direction[i]))
            if v == "decided":
                state[i], verdict[i], seeds[i] = 1, direction[i], n_k
            elif v == "futile":
                state[i], seeds[i] = 2, n_k
    hit = (state == 1) & ((verdict == right) | (right == 0))
    return dict(
        rate=float(hit.mean()),
        se=float(math.sqrt(max(hit.mean() * (1 - hit.mean()), 1e-12) / reps)),
        seeds=float(seeds.mean()),
        fixed=float(fixed.mean()),
        peek=float(peek.mean()),
        wrong=float(((state == 1) & (verdict == -1)).mean()) if d > 0 else 0.0,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=4000)
    ap.add_argument("--looks", type=int, nargs="+", default=list(DEFAULT_LOOKS))
    ap.add_argument("--futility", type=float, default=Design.futility)
    ap.add_argument("--futility-from", type=float, default=Design.futility_from)
    ap.add_argument("--gamma", type=float, default=Design.gamma, help="HSD's gamma")
    ap.add_argument("--obf", action="store_true", help="O'Brien-Fleming-type spending")
    ap.add_argument("--effects", type=float, nargs="+", default=[0.0, 0.5, 1.0, 1.5])
    args = ap.parse_args()
    design = Design(tuple(args.looks), futility=args.futility, futility_from=args.futility_from,
                    gamma=None if args.obf else args.gamma)  # fmt: skip
    levels = ", ".join(f"{p:.5f}" for p in design.levels)
    print(f"looks {design.looks} seeds per run, alpha {design.alpha}, nominal levels {levels}")
    spending = "O'Brien-Fleming-type" if design.gamma is None else f"HSD gamma {design.gamma:g}"
    print(
        f"spending: {spending}; futility: conditional power below {design.futility} from "
        f"{design.futility_from:.0%} of the seeds; {args.reps} pairs per cell\n"
    )
    n = design.looks[-1]
    head = (
        f"{'outcomes':<10}{'d':>5}{'sequential':>18}{'seeds/run':>11}"
        f"{f'fixed {n}':>10}{'peeking':>9}"
    )
    print(head + "\n" + "-" * len(head))
    for kind in ("normal", "lognormal", "bimodal"):
        for d in args.effects:
            r = simulate(kind, d, design, args.reps)
            rate = f"{r['rate']:.3f} ± {r['se']:.3f}"
            print(
                f"{kind:<10}{d:>5.1f}{rate:>18}{r['seeds']:>11.1f}{r['fixed']:>10.3f}"
                f"{r['peek']:>9.3f}"
            )
    print(
        "\nAt d = 0 the rates are type-I rates (a decision either way); elsewhere the power "
        "(decided for the better run). seeds/run: expected seeds per run at the stop; the "
        f"fixed design always uses {n}."
    )


if __name__ == "__main__":
    main()
