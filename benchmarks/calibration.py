"""How well rlsweep's tests and intervals hold their stated levels, on synthetic runs with a
known truth (no training). Prints one table; docs/statistics.md quotes it.

    python benchmarks/calibration.py [--reps 1000]

Rows: for 3, 5 and 10 seeds per run and three shapes of per-seed results (normal;
lognormal, skewed like regrets; bimodal, 40% of seeds stuck at -500 as on Acrobot-v1):
- null: two runs from the same distribution; how often ``compare_means`` decides either
  way (the nominal rate is at most 5%);
- power: a shift of one standard deviation (normal), how often it is detected;
- coverage of the 95% interval of the difference (``shift_ci``, the inverted permutation
  test) under a pure shift, and under unequal spreads (normal, sd 3:1);
- for contrast, the percentile bootstrap of the mean over seeds (what rliable's and the
  earlier report's intervals were) and the Student t interval of the mean.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rlsweep.analysis import stats


def draw(rng, kind: str, n: int) -> np.ndarray:
    if kind == "normal":
        return rng.normal(0.0, 40.0, n)
    if kind == "lognormal":
        return 40 * rng.lognormal(0.0, 1.0, n)
    return np.where(rng.random(n) < 0.4, -500.0, rng.normal(-100, 10, n))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=1000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    reps = args.reps
    print(f"{reps} repetitions per cell; intervals 95%, tests two-sided at 5%\n")
    head = (
        f"{'seeds':>5} {'shape':<10} {'null decided':>12} {'power (1 sd)':>12} "
        f"{'cover shift':>11} {'cover 3:1 sd':>12} {'pct boot':>9} {'t mean':>7}"
    )
    print(head)
    print("-" * len(head))
    t0 = time.perf_counter()
    for n in (3, 5, 10):
        for kind in ("normal", "lognormal", "bimodal"):
            null = power = cov = cov_sd = pct = tmean = total = total_sd = 0
            sd = np.std(draw(np.random.default_rng(1), kind, 100_000))
            truth = {"normal": 0.0, "lognormal": 40 * np.exp(0.5), "bimodal": -0.4 * 500 - 60}
            for _ in range(reps):
                a, b = draw(rng, kind, n), draw(rng, kind, n)
                null += stats.compare_means(a, b).decided
                power += stats.compare_means(a + sd, b).direction == 1
                ci = stats.shift_ci(a + 30.0, b)
                if ci is not None:
                    cov += ci[0] <= 30.0 <= ci[1]
                    total += 1
                if kind == "normal":
                    ci = stats.shift_ci(rng.normal(30.0, 3.0, n), rng.normal(0.0, 1.0, n))
                    if ci is not None:
                        cov_sd += ci[0] <= 30.0 <= ci[1]
                        total_sd += 1
                boot = a[rng.integers(0, n, size=(2000, n))].mean(axis=1)
                lo, hi = np.quantile(boot, [0.025, 0.975])
                pct += lo <= truth[kind] <= hi
                m = stats.mean_ci(a)
                tmean += m is not None and m[0] <= truth[kind] <= m[1]

            def frac(k, m=reps):
                return f"{k / m:.3f}" if m else "–"

            print(
                f"{n:>5} {kind:<10} {frac(null):>12} {frac(power):>12} "
                f"{frac(cov, total):>11} {frac(cov_sd, total_sd) if kind == 'normal' else '':>12}"
                f" {frac(pct):>9} {frac(tmean):>7}"
            )
    print(f"\n{time.perf_counter() - t0:.0f} s")
    print(
        "At 3 vs 3 seeds the exact test cannot reach p < 0.05 (smallest p = 0.1): "
        "compare_means says 'too few seeds' and gives no interval, hence 0 and '–'."
    )


if __name__ == "__main__":
    main()
