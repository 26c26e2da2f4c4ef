"""Is learning unchanged in bfloat16? Each preset trained on the same seeds in float32 and
in bfloat16, compared with rlsweep's own statistics as an equivalence test.

    python benchmarks/precision_study.py [--presets cartpole-reinforce ...] [--seeds 10]
        [--margin 0.1] [--out runs/precision-study]

For every preset (default: all 8 of the report), two runs of ``--seeds`` seeds (0, 1, ...)
over the preset's full budget, ``precision = fp32`` and ``bf16``, written under ``--out``
(finished runs are reused, so the study resumes). Then ``rlsweep compare --equivalence``'s
machinery on each pair: for regret and for final performance (mean return of the last
100 episodes), the difference fp32 minus bf16 with its 90% interval, and the TOST
(two one-sided permutation tests of Welch's t) at the margin ``--margin`` times the
float32 run's mean. Prints a markdown table (docs/precision.md holds the measured one)
and, for each preset, whether the usual two-sided test sees any difference.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rlsweep import from_dict
from rlsweep.analysis.compare import compare_runs
from rlsweep.experiment import run_experiment
from rlsweep.presets import REPORT_GRID, load_preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=list(REPORT_GRID))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, help="default: the preset's (500)")
    ap.add_argument("--margin", type=float, default=0.1)
    ap.add_argument("--out", default="runs/precision-study")
    args = ap.parse_args()
    rows = []
    for name in args.presets:
        runs = {}
        for precision in ("fp32", "bf16"):
            fields = {**load_preset(name), "seeds": args.seeds, "eval_episodes": 0}
            if args.episodes:
                fields["episodes"] = args.episodes
            if precision != "fp32":
                fields["precision"] = precision
            cfg = from_dict(fields)
            out = Path(args.out) / f"{name}-{precision}"
            runs[precision] = run_experiment(cfg, out, progress=False)
            s = runs[precision].summary
            print(
                f"{name} {precision}: regret {s['mean_regret']:,.0f}, "
                f"{s['env_steps_per_s']:,.0f} steps/s",
                flush=True,
            )
        data = compare_runs([runs["fp32"], runs["bf16"]], ["fp32", "bf16"], args.margin)
        (pair,) = data["pairs"]
        rows.append((name, data["runs"], pair))
    pct = f"{100 * args.margin:g}%"
    print(
        f"\n| preset | metric | fp32 mean | bf16 mean | fp32 - bf16 [90% CI] | margin ±{pct} "
        "| TOST p | equivalent | two-sided p |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---|---:|")
    for name, summaries, pair in rows:
        by = {r["name"]: r for r in summaries}
        for key in ("regret", "final"):
            eq, two = pair["equivalence"][key], pair["tests"][key]
            m16, m32 = by["bf16"][key]["mean"], by["fp32"][key]["mean"]
            ci = eq["ci"]
            ci_text = f"[{ci[0]:,.1f}, {ci[1]:,.1f}]" if ci else "–"
            margin = args.margin * abs(m32)
            p_text = "–" if eq["p"] is None else f"{eq['p']:.3g}"
            two_p = "–" if two["p"] is None else f"{two['p']:.3g}"
            print(
                f"| {name} | {key} | {m32:,.1f} | {m16:,.1f} | {eq['estimate']:,.1f} {ci_text} "
                f"| ±{margin:,.1f} | {p_text} | {'yes' if eq['direction'] == 1 else 'no'} "
                f"| {two_p} |"
            )


if __name__ == "__main__":
    main()
