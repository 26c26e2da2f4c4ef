"""``rlsweep compare RUN ... --until-decided``: seeds added only where a comparison is
still open, with the error rates of ``analysis.sequential.Design`` over all the looks.

At look ``k`` every run an open claim needs is brought to ``n_k`` seeds: the seeds it
lacks train as a run of their own (the run's configuration, the next seeds) in
``RUN/more/seeds-<first>-<last>``, so the finished run is never touched and a stopped
look resumes where it stopped (``run_experiment`` reuses a finished folder and resumes a
checkpointed one). Each run's first ``n_k`` seeds, its own and its extensions', are then
compared with ``compare_runs``; the claims are every pair's ``final`` and ``regret``
comparisons (regret where the task has a G_max), one family (``family_step``: Holm's
step-down at each look). A claim is decided, stopped for futility, or left open for the
next look; the last look closes every claim. Every look is appended to each run's
``RUN/more/looks.json``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rlsweep.analysis.compare import compare_runs
from rlsweep.analysis.sequential import Design, family_step
from rlsweep.config import ConfigError
from rlsweep.run_folder import RunResult, is_finished_run, load_run, read_summary

SEQUENTIAL_METRICS = ("final", "regret")
WORDS = {"decided": "decided", "futile": "undecided", "open": "open"}  # as printed


def extensions(path: Path) -> list[Path]:
    """The finished extension runs of the run at ``path``, in seed order."""
    more = Path(path) / "more"
    if not more.is_dir():
        return []
    found = [p for p in more.iterdir() if p.name.startswith("seeds-") and is_finished_run(p)]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def combined(run: RunResult, n: int) -> RunResult:
    """The run's first ``n`` seeds: its own, then its extensions' (``RUN/more``)."""
    parts = [run] + [load_run(p, params=False) for p in extensions(run.path)]
    seeds = [s for r in parts for s in r.seeds]
    if seeds[:n] != list(range(run.config.seed, run.config.seed + n)):
        raise ConfigError(f"{str(run.path)!r}: its seeds and extensions do not run 0..{n - 1}")

    def cat(get):
        return np.concatenate([get(r) for r in parts])[:n]

    names = set.intersection(*(set(r.metrics) for r in parts))
    diverged = [np.asarray(r.diverged, bool) if len(r.diverged) else np.zeros(len(r.seeds), bool)
                for r in parts]  # fmt: skip
    return RunResult(
        config=run.config.replace(seeds=n),
        seeds=seeds[:n],
        returns=cat(lambda r: r.returns),
        lengths=cat(lambda r: r.lengths),
        end_steps=cat(lambda r: r.end_steps),
        metrics={k: cat(lambda r, k=k: r.metrics[k]) for k in names},
        params=[],
        eval_returns=None,
        summary={"complete": True},
        path=run.path,
        diverged=np.concatenate(diverged)[:n],
    )


def seeds_available(run: RunResult) -> int:
    """The run's seeds and its finished extensions' (their summaries: no episodes read)."""
    return len(run.seeds) + sum(len(read_summary(p)["seeds"]) for p in extensions(run.path))


def seconds_per_seed(run: RunResult) -> float | None:
    """What one more seed of ``run`` costs, from its own summary (its whole wall time over
    its seeds: compilation, training and evaluation); None where it has no timing."""
    wall = run.summary.get("wall_time_s")
    return float(wall) / len(run.seeds) if wall and run.seeds else None


def _append_look(path: Path, record: dict) -> None:
    out = Path(path) / "more" / "looks.json"
    out.parent.mkdir(exist_ok=True)
    looks = json.loads(out.read_text()) if out.is_file() else []
    looks.append(record)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(looks, indent=2))
    tmp.replace(out)  # a look is recorded whole or not at all


def until_decided(
    paths: list[str | Path],
    names: list[str] | None,
    design: Design,
    train: Callable[[Any, Path], bool],
    log: Callable[[str], None] = print,
    budget: float | None = None,
) -> dict:
    """Compare the runs at ``paths`` look by look (module docstring). ``train(config,
    out)`` trains one extension run and says whether it finished (False: the user stopped
    it; the comparison then ends with the open claims still open). Before each look's
    training the log says what it trains and about how long that takes (each run's own
    seconds per seed); with ``budget`` (seconds), a look that would end past it is not
    started, and the claims it would have tested stay open. Returns a JSON-ready record:
    the design, every look's seeds and verdicts, and each claim's outcome."""
    start = time.perf_counter()
    runs = [load_run(p, params=False) for p in paths]
    names = names or [Path(p).name for p in paths]
    if len(set(names)) != len(names):
        raise ConfigError("--until-decided: give the runs distinct names (--names)")
    claims: dict[str, dict] = {}
    looks: list[dict] = []
    decided: set[str] = set()
    stopped = False
    for k, n in enumerate(design.looks):
        open_claims = [c for c, rec in claims.items() if rec["verdict"] == "open"]
        needed = set(range(len(runs))) if k == 0 else {
            i for c in open_claims for i in claims[c]["runs"]
        }  # fmt: skip
        plan = []  # (run, first new seed, how many)
        for i in sorted(needed):
            have = seeds_available(runs[i])
            if have < n:
                plan.append((i, runs[i].config.seed + have, n - have))
        costs = [seconds_per_seed(runs[i]) for i, _, _ in plan]
        estimate = sum(c * m for c, (_, _, m) in zip(costs, plan)) if None not in costs else None
        if plan:
            what = ", ".join(f"{names[i]} seeds {a}-{a + m - 1}" for i, a, m in plan)
            about = f"; about {estimate:.0f} s" if estimate is not None else ""
            log(f"look {k + 1} ({n} seeds per run): training {what}{about}")
        left = None if budget is None else budget - (time.perf_counter() - start)
        if plan and left is not None and estimate is not None and estimate > left:
            log(f"stopping before look {k + 1}: it would take about {estimate:.0f} s, more "
                f"than the {max(left, 0):.0f} s left of --budget; {len(open_claims)} claims "
                "stay open")  # fmt: skip
            stopped = True
            break
        t_train = time.perf_counter()
        for i, first, m in plan:
            cfg = runs[i].config.replace(seed=first, seeds=m)
            if not train(cfg, Path(runs[i].path) / "more" / f"seeds-{first}-{first + m - 1}"):
                stopped = True
                break
        if stopped:
            log(f"stopped during look {k + 1}; {len(open_claims)} claims stay open")
            break
        train_s = time.perf_counter() - t_train
        merged = [combined(runs[i], n) if i in needed else None for i in range(len(runs))]
        present = [i for i in range(len(runs)) if merged[i] is not None]
        data = compare_runs([merged[i] for i in present], [names[i] for i in present])
        ps, dirs = {}, {}
        for pair in data["pairs"]:
            ia, ib = names.index(pair["a"]), names.index(pair["b"])
            for metric in SEQUENTIAL_METRICS:
                if metric not in pair["tests"]:
                    continue
                claim = f"{pair['a']} vs {pair['b']}: {metric}"
                if k and claims.get(claim, {}).get("verdict") != "open":
                    continue
                t = pair["tests"][metric]
                claims.setdefault(claim, {"runs": [ia, ib], "metric": metric, "looks": []})
                ps[claim], dirs[claim] = t["p"], int(t["direction"])
        undecided = len(claims) - len(decided)
        tested = family_step(design, k, ps, dirs, undecided)
        verdicts = {claim: verdict for claim, (verdict, _) in tested.items()}
        for claim, (verdict, level) in tested.items():
            rec = claims[claim]
            rec["looks"].append({"look": k + 1, "seeds": n, "p": ps[claim], "level": level})
            rec.update(verdict=verdict, seeds=n, p=ps[claim], direction=dirs[claim],
                       level=level)  # fmt: skip
            if verdict == "decided":
                decided.add(claim)
        look = {"look": k + 1, "seeds": n, "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "train_s": round(train_s, 1), "verdicts": verdicts,
                "levels": {c: level for c, (_, level) in tested.items()}}  # fmt: skip
        looks.append(look)
        for i in sorted(needed):
            _append_look(runs[i].path, look)
        summary = "; ".join(f"{c} {WORDS[v]}" for c, v in verdicts.items())
        log(f"look {k + 1} ({n} seeds per run): {summary}")
        if all(rec["verdict"] != "open" for rec in claims.values()):
            break
    return {
        "design": {"looks": list(design.looks), "alpha": design.alpha,
                   "levels": list(design.levels), "futility": design.futility,
                   "futility_from": design.futility_from, "gamma": design.gamma},
        "looks": looks,
        "claims": {c: {k: v for k, v in rec.items() if k != "runs"} for c, rec in claims.items()},
        "stopped": stopped,
    }  # fmt: skip


def format_until_decided(record: dict) -> str:
    """The table ``compare --until-decided`` prints at the end."""
    d = record["design"]
    lines = [
        f"looks at {', '.join(map(str, d['looks']))} seeds per run; two-sided error rate "
        f"{d['alpha']:g} over all of them and every claim (Holm)",
        "",
        f"{'claim':<48} {'verdict':<9} {'seeds':>5} {'p':>9} {'level':>9}",
    ]
    lines.append("-" * len(lines[-1]))
    for claim, rec in record["claims"].items():
        verdict = WORDS[rec["verdict"]]
        if rec["verdict"] == "decided":
            verdict += " +" if rec["direction"] > 0 else " -"
        p = "-" if rec["p"] is None else f"{rec['p']:.3g}"
        lines.append(f"{claim[:48]:<48} {verdict:<9} {rec['seeds']:>5} {p:>9} "
                     f"{rec['level']:>9.3g}")  # fmt: skip
    lines.append("")
    lines.append("decided +: the first run is better; -: the second; undecided: stopped at "
                 "the last look or for futility")  # fmt: skip
    return "\n".join(lines)


__all__ = ["combined", "extensions", "format_until_decided", "until_decided"]
