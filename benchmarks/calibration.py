"""How well rlsweep's verdict tests hold their level on the outcomes RL produces: synthetic
per-seed results with a known truth, no training. Prints one table; docs/statistics.md
quotes it.

    python benchmarks/calibration.py [--reps 1000] [--family]

Rows, each under the null of the row's own test (rate of a verdict either way; nominal at
most 0.05) or as the coverage of its 95% interval (nominal at least 0.95):
- two runs (``stats.compare_means``: Welch's t and the superiority test both required),
  against the permutation test of Welch's t alone
  and Welch's t alone: equal spreads, spreads 3:1 at 5 v 5 and 4 v 6 both ways, a run
  with 30% stuck seeds against a unimodal run (placed so that P(A > B) = 1/2), skewed
  (lognormal) runs;
- Welch's interval of a difference of means: a shift, spreads 3:1, stuck fractions 0.2
  against 0.6 and 0 against 0.4;
- censored times to threshold (``compare_censored``), a third of the seeds censored;
- one run's paired per-seed effect (``one_sample``, the sign test) against the one-sample
  t test, at 10 seeds: skewed with median 0, a stuck/learner mixture with median 0;
- power: ``compare_means`` on normal runs shifted 1 and 2 sd, and at the minimum
  detectable effect an undecided row reports (``means_mde``, the verdict's own test)
  against Welch's formula alone (``welch_mde``), at 5 v 5, 10 v 10 with spreads 3:1 and
  20 v 20;
- ``--family``: ten independent null rows, the chance that any is decided, unadjusted
  against Holm's adjusted p-values.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy import stats as sps

from rlsweep.analysis import stats


def stuck_mixture(rng, shape, stuck, lo=-500.0, mu=-100.0, sd=25.0):
    return np.where(rng.random(shape) < stuck, lo, rng.normal(mu, sd, shape))


def two_run_nulls(rng):
    z = sps.norm.ppf(0.5 / 0.7)  # B placed so that 0.7 P(learner > B) = 1/2
    return {
        "normal, 5 v 5": lambda: (rng.normal(0, 1, 5), rng.normal(0, 1, 5)),
        "sd 3:1, 5 v 5": lambda: (rng.normal(0, 3, 5), rng.normal(0, 1, 5)),
        "sd 3:1, 4 (wide) v 6": lambda: (rng.normal(0, 3, 4), rng.normal(0, 1, 6)),
        "sd 3:1, 6 (wide) v 4": lambda: (rng.normal(0, 3, 6), rng.normal(0, 1, 4)),
        "sd 3:1, 4 (wide) v 5": lambda: (rng.normal(0, 3, 4), rng.normal(0, 1, 5)),
        "30% stuck v unimodal, P(A>B) = 1/2": lambda: (
            stuck_mixture(rng, 5, 0.3),
            rng.normal(-100 - z * math.hypot(25, 25), 25, 5),
        ),
        "lognormal, 5 v 5": lambda: (rng.lognormal(0, 1, 5), rng.lognormal(0, 1, 5)),
        "40% stuck v 40% stuck": lambda: (stuck_mixture(rng, 5, 0.4), stuck_mixture(rng, 5, 0.4)),
    }


def rate(k: int, reps: int) -> str:
    return f"{k / reps:.3f} ± {2 * math.sqrt(max(k, 1) / reps * (1 - k / reps) / reps):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=1000)
    ap.add_argument("--family", action="store_true", help="also the family-wise error rates")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    reps = args.reps
    t0 = time.perf_counter()
    print(f"{reps} repetitions per row; tests two-sided at 5%; ± two standard errors\n")
    head = (
        f"{'two runs, equal in the null':<38} {'rlsweep':>14} {'perm. Welch':>14} {'Welch t':>14}"
    )
    print(head + "\n" + "-" * len(head))
    for name, draw in two_run_nulls(rng).items():
        ours = perm = welch = 0
        for k in range(reps):
            a, b = draw()
            ours += stats.compare_means(a, b, rng=k).decided
            perm += stats._Welch(len(a), len(b), k).p(a, b) < 0.05
            welch += sps.ttest_ind(a, b, equal_var=False).pvalue < 0.05
        print(f"{name:<38} {rate(ours, reps):>14} {rate(perm, reps):>14} {rate(welch, reps):>14}")

    print(f"\n{'coverage of the 95% interval of a difference':<48} {'Welch':>14}")
    cases = {
        "shift of 1 sd, normal, 5 v 5": (rng.normal(1, 1, (reps, 5)), rng.normal(0, 1, (reps, 5)), 1),
        "sd 3:1, 4 (wide) v 6": (rng.normal(0, 3, (reps, 4)), rng.normal(0, 1, (reps, 6)), 0),
        "stuck 0.2 v 0.6, 5 v 5": (
            stuck_mixture(rng, (reps, 5), 0.2), stuck_mixture(rng, (reps, 5), 0.6), 160
        ),
        "stuck 0 v 0.4, 5 v 5": (
            stuck_mixture(rng, (reps, 5), 0.0), stuck_mixture(rng, (reps, 5), 0.4), 160
        ),
    }  # fmt: skip
    for name, (a, b, truth) in cases.items():
        lo, hi = sps.ttest_ind(a, b, axis=1, equal_var=False).confidence_interval(0.95)
        k = int(np.sum((lo <= truth) & (truth <= hi)))
        print(f"{name:<48} {rate(k, reps):>14}")

    print(f"\n{'censored times, equal in the null':<38} {'rlsweep':>14}")

    def times(n, spread=300):
        t = rng.integers(100, 100 + 2 * spread, size=n).astype(float)
        return [None if v > 500 else v for v in t]

    for name, draw in {
        "a third censored, 5 v 5": lambda: (times(5), times(5)),
        "a third censored, 4 v 6": lambda: (times(4), times(6)),
    }.items():
        k = sum(stats.compare_censored(*draw(), 500, rng=i).decided for i in range(reps))
        print(f"{name:<38} {rate(k, reps):>14}")

    print(f"\n{'one run, paired effect, median 0':<38} {'sign test':>14} {'one-sample t':>14}")
    for name, draw in {
        "skewed (lognormal - 1), 10 seeds": lambda: rng.lognormal(0, 1, 10) - 1.0,
        "stuck/learner mixture, 10 seeds": lambda: np.where(
            rng.random(10) < 0.5, rng.normal(0.01, 0.005, 10), -rng.lognormal(-2, 1, 10)
        ),
    }.items():
        ours = t = 0
        for _ in range(reps):
            x = draw()
            ours += stats.one_sample(x, "x").decided
            t += sps.ttest_1samp(x, 0.0).pvalue < 0.05
        print(f"{name:<38} {rate(ours, reps):>14} {rate(t, reps):>14}")

    print(f"\n{'power on normal runs, 5 v 5':<38} {'rlsweep':>14} {'Welch t':>14}")
    for d in (1.0, 2.0):
        ours = welch = 0
        for k in range(reps):
            a, b = rng.normal(d, 1, 5), rng.normal(0, 1, 5)
            ours += stats.compare_means(a, b, rng=k).direction == 1
            welch += sps.ttest_ind(a, b, equal_var=False).pvalue < 0.05
        print(f"{f'shift of {d:.2f} sd':<38} {rate(ours, reps):>14} {rate(welch, reps):>14}")

    # what an undecided row reports: the verdict's test at the effect it says it could detect
    print(
        f"\n{'power of the verdict at the reported MDE':<38} {'means_mde':>14} {'welch_mde':>14}"
        "   (nominal 0.80)"
    )
    for name, (sa, sb, n) in {
        "5 v 5, equal spreads": (1.0, 1.0, 5),
        "10 v 10, spreads 3:1": (3.0, 1.0, 10),
        "20 v 20, equal spreads": (1.0, 1.0, 20),
    }.items():
        r = reps if n < 20 else max(reps // 4, 100)  # 20 v 20 resamples: 4x fewer draws
        row = []
        for mde in (stats.means_mde(sa, sb, n, n), stats.welch_mde(sa, sb, n, n)):
            k = sum(
                stats.compare_means(rng.normal(mde, sa, n), rng.normal(0, sb, n), rng=i).direction
                == 1
                for i in range(r)
            )
            row.append(f"{mde:.2f}: {rate(k, r)}")
        print(f"{name + (f' ({r} reps)' if r != reps else ''):<38} {row[0]:>20} {row[1]:>20}")

    if args.family:
        print(f"\n{'ten null rows (exact tests)':<38} {'any decided':>14}")
        ps = rng.random((max(reps, 2000), 10))
        raw = int(np.sum((ps < 0.05).any(axis=1)))
        holm = int(sum(min(stats.holm(list(p))) < 0.05 for p in ps))
        print(f"{'unadjusted, 5% each':<38} {rate(raw, len(ps)):>14}")
        print(f"{'Holm-adjusted':<38} {rate(holm, len(ps)):>14}")
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
