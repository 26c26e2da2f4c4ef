"""Compare the PyTorch cross-check of the Acrobot-v1 REINFORCE presets (acrobot_crosscheck.py)
with rlsweep runs of the same presets, using rlsweep's comparison machinery.

    python benchmarks/peers/acrobot_compare.py --torch /tmp/acrobot_crosscheck \\
        --run acrobot-reinforce=runs/xc/fused-none --run acrobot-reinforce=runs/xc/host-none \\
        --run acrobot-reinforce-td0=runs/xc/fused-td0 ...

Per preset and source: seeds, seeds stuck at the end (every one of their last 100 episodes
ran the full 500 steps), final performance and regret (mean +- std over seeds, ddof=1).
Per preset, each rlsweep run against PyTorch: regret and final performance with the exact
permutation test and its interval (``rlsweep.analysis.stats.compare_means``), and the
stuck fraction with Fisher's exact test. Needs rlsweep (not torch).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import stats as sps

from rlsweep.analysis import stats
from rlsweep.experiment import load_run

LAST, MAX_LEN = 100, 500


def torch_runs(folder: Path, preset: str) -> tuple[np.ndarray, np.ndarray]:
    rows = [json.loads(p.read_text()) for p in sorted((folder / preset).glob("seed*.json"))]
    return (
        np.array([r["returns"] for r in rows], float),
        np.array([r["lengths"] for r in rows], int),
    )


def summary(returns: np.ndarray, lengths: np.ndarray) -> dict:
    final = returns[:, -LAST:].mean(axis=1)
    regret = -returns.sum(axis=1)  # G_max = 0 on Acrobot-v1
    stuck = (lengths[:, -LAST:] == MAX_LEN).all(axis=1)
    return dict(final=final, regret=regret, stuck=stuck, n=len(final))


def fmt(x: np.ndarray, f: str = "{:.1f}") -> str:
    sd = np.std(x, ddof=1) if len(x) > 1 else float("nan")
    return f"{f.format(x.mean())} ± {f.format(sd)}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--torch", type=Path, required=True, help="acrobot_crosscheck.py's --out")
    ap.add_argument("--run", action="append", default=[], help="PRESET=RUN_FOLDER (repeatable)")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    args = ap.parse_args()
    by_preset: dict[str, list[tuple[str, dict]]] = {}
    for spec in args.run:
        preset, folder = spec.split("=", 1)
        run = load_run(folder)
        ok = ~run.diverged
        by_preset.setdefault(preset, []).append(
            (Path(folder).name, summary(run.returns[ok].astype(float), run.lengths[ok]))
        )
    out = {}
    for preset, runs in by_preset.items():
        ref = summary(*torch_runs(args.torch, preset))
        print(f"\n{preset}")
        head = f"  {'source':<22}{'seeds':>6}{'stuck':>8}{'final':>20}{'regret':>26}"
        print(head + "\n  " + "-" * (len(head) - 2))
        for name, s in [("PyTorch reference", ref)] + runs:
            print(
                f"  {name:<22}{s['n']:>6}{int(s['stuck'].sum()):>5}/{s['n']:<2}"
                f"{fmt(s['final']):>20}{fmt(s['regret'], '{:,.0f}'):>26}"
            )
        rows = []
        for name, s in runs:
            reg = stats.compare_means(s["regret"], ref["regret"], "regret")
            fin = stats.compare_means(s["final"], ref["final"], "final")
            table = [
                [int(s["stuck"].sum()), int((~s["stuck"]).sum())],
                [int(ref["stuck"].sum()), int((~ref["stuck"]).sum())],
            ]
            fisher_p = float(sps.fisher_exact(table).pvalue)
            rows.append(dict(run=name, regret=reg.to_dict(), final=fin.to_dict(), stuck_p=fisher_p))
            for t in (reg, fin):
                ci = "–" if t.ci is None else f"[{t.ci[0]:,.1f}, {t.ci[1]:,.1f}]"
                p = "–" if t.p is None else f"{t.p:.3g}"
                print(f"  {name} - PyTorch, {t.metric}: {t.estimate:,.1f} {ci}, p = {p}")
            print(f"  {name} vs PyTorch, stuck fraction: Fisher exact p = {fisher_p:.3g}")
        out[preset] = dict(
            torch={k: v.tolist() if hasattr(v, "tolist") else v for k, v in ref.items()},
            runs=rows,
        )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
