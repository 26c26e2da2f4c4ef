"""Seeds added only where a claim is still open, with the error rates of
``analysis.sequential.Design`` over all the looks: ``rlsweep compare RUN ...
--until-decided`` (every pair's final performance and regret) and ``rlsweep report
--until-decided`` (the seed study's claims, ``seedreport.claims``) run the same loop,
``until_decided``, with their own family of claims.

At look ``k`` every run an open claim needs is brought to ``n_k`` seeds: the seeds it
lacks train as a run of their own (the run's configuration, the next seeds) in
``RUN/more/seeds-<first>-<last>``, so the finished run is never touched and a stopped
look resumes where it stopped (a finished folder is reused, a checkpointed one resumed).
Each run's first ``n_k`` seeds, its own and its extensions', are then read by the
caller's tests; the claims the first look reads are one family (``family_step``: Holm's
step-down at each look). A claim is decided, stopped for futility, or left open for the
next look; the last look closes every claim. Every look is appended to each run's
``RUN/more/looks.json``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rlsweep.analysis import stats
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
    """The run's first ``n`` seeds: its own, then its extensions' (``RUN/more``). Its
    summary is the run's own with the seeds, the times summed over the parts used, and the
    Gymnasium evaluation over those seeds where every part has one."""
    parts = [run] + [load_run(p, params=False) for p in extensions(run.path)]
    seeds = [s for r in parts for s in r.seeds]
    if seeds[:n] != list(range(run.config.seed, run.config.seed + n)):
        raise ConfigError(f"{str(run.path)!r}: its seeds and extensions do not run 0..{n - 1}")
    used = []
    for r in parts:
        if sum(len(u.seeds) for u in used) < n:
            used.append(r)

    def cat(get):
        return np.concatenate([get(r) for r in used])[:n]

    names = set.intersection(*(set(r.metrics) for r in used))
    diverged = cat(lambda r: np.asarray(r.diverged, bool) if len(r.diverged)
                   else np.zeros(len(r.seeds), bool))  # fmt: skip
    evals = None
    if all(r.eval_returns is not None for r in used):
        evals = cat(lambda r: r.eval_returns)
    summary = {
        **run.summary,
        "seeds": seeds[:n],
        "extensions": [r.path.name for r in used[1:]],
        "per_seed": [row for r in used for row in r.summary.get("per_seed", [])][:n],
        "diverged_seeds": [s for s, d in zip(seeds, diverged) if d],
    }
    returns = cat(lambda r: r.returns)
    ok = returns[~diverged]
    n_last = run.summary.get("last_n") or min(100, run.config.episodes)
    last, g_max = stats.last_mean(ok, n_last), run.summary.get("g_max")
    regret = stats.regret(ok, g_max) if g_max is not None else None
    for key, x in ((f"return_last{n_last}", last), ("regret", regret)):
        if x is not None and len(x):
            summary[f"mean_{key}"] = float(np.mean(x))
            summary[f"std_{key}"] = float(np.std(x, ddof=1)) if len(x) > 1 else None
    for key in ("wall_time_s", "train_time_s", "compile_time_s", "eval_time_s", "env_steps"):
        values = [r.summary.get(key) for r in used]
        summary[key] = sum(values) if None not in values else None
    if evals is not None and (~diverged).any():
        ok = evals[~diverged]
        std = float(np.std(ok, ddof=1)) if ok.size > 1 else None
        summary["eval"] = {**(run.summary.get("eval") or {}), "mean_return": float(ok.mean()),
                           "std_return": std}  # fmt: skip
    elif evals is None:
        summary["eval"] = None
    return RunResult(
        config=run.config.replace(seeds=n),
        seeds=seeds[:n],
        returns=returns,
        lengths=cat(lambda r: r.lengths),
        end_steps=cat(lambda r: r.end_steps),
        metrics={k: cat(lambda r, k=k: r.metrics[k]) for k in names},
        params=[],
        eval_returns=evals,
        summary=summary,
        path=run.path,
        diverged=diverged,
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


@dataclass
class Reading:
    """One claim's test at a look: its two-sided ``p`` (None where these seeds are too few
    for its test), the direction it found, the runs it reads (their names) and what the
    caller keeps of it (``row``: shown beside the verdict)."""

    p: float | None
    direction: int
    runs: tuple[str, ...]
    row: dict = field(default_factory=dict)


Reader = Callable[[dict[str, RunResult]], dict[str, Reading]]
Trainer = Callable[[list[tuple[Any, Path]]], bool]


def extension_path(run: RunResult, first: int, m: int) -> Path:
    """Where the seeds ``first .. first + m - 1`` of ``run`` train: ``RUN/more/seeds-a-b``."""
    return Path(run.path) / "more" / f"seeds-{first}-{first + m - 1}"


def until_decided(
    runs: dict[str, RunResult],
    read: Reader,
    design: Design,
    train: Trainer,
    log: Callable[[str], None] = print,
    budget: float | None = None,
) -> dict:
    """Test a family of claims about ``runs`` (by name) look by look (module docstring).

    ``read(merged)`` tests every claim it can on the runs given, each at the seeds of the
    look, and returns the readings by claim name; the claims the first look reads are the
    family. ``train([(config, out), ...])`` trains one look's extension runs and says
    whether they all finished (False: the user stopped it; the comparison then ends with
    the open claims still open). Before each look's training the log says what it trains
    and about how long that takes (each run's own seconds per seed); with ``budget``
    (seconds), a look that would end past it is not started, and the claims it would have
    tested stay open. Returns a JSON-ready record: the design, every look's seeds and
    verdicts, and each claim's outcome (its looks, and its last reading's ``row``)."""
    start = time.perf_counter()
    claims: dict[str, dict] = {}
    needs: dict[str, tuple[str, ...]] = {}
    looks: list[dict] = []
    decided: set[str] = set()
    stopped = False
    for k, n in enumerate(design.looks):
        open_claims = [c for c, rec in claims.items() if rec["verdict"] == "open"]
        needed = sorted(runs) if k == 0 else sorted({r for c in open_claims for r in needs[c]})
        plan = []  # (run name, first new seed, how many)
        for name in needed:
            have = seeds_available(runs[name])
            if have < n:
                plan.append((name, runs[name].config.seed + have, n - have))
        costs = [seconds_per_seed(runs[name]) for name, _, _ in plan]
        estimate = sum(c * m for c, (_, _, m) in zip(costs, plan)) if None not in costs else None
        if plan:
            what = ", ".join(f"{name} seeds {a}-{a + m - 1}" for name, a, m in plan)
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
        items = [
            (runs[name].config.replace(seed=first, seeds=m), extension_path(runs[name], first, m))
            for name, first, m in plan
        ]
        if items and not train(items):
            log(f"stopped during look {k + 1}; {len(open_claims)} claims stay open")
            stopped = True
            break
        train_s = time.perf_counter() - t_train
        readings = read({name: combined(runs[name], n) for name in needed})
        if k:  # the family is the first look's; a claim decided or stopped is not retested
            readings = {c: r for c, r in readings.items() if c in open_claims}
        for claim, r in readings.items():
            claims.setdefault(claim, {"looks": []})
            needs[claim] = r.runs
        undecided = len(claims) - len(decided)
        tested = family_step(
            design, k, {c: r.p for c, r in readings.items()},
            {c: r.direction for c, r in readings.items()}, undecided,
        )  # fmt: skip
        for claim, (verdict, level) in tested.items():
            r, rec = readings[claim], claims[claim]
            rec["looks"].append({"look": k + 1, "seeds": n, "p": r.p, "level": level,
                                 "verdict": verdict})  # fmt: skip
            rec.update(verdict=verdict, seeds=n, p=r.p, direction=r.direction, level=level,
                       **r.row)  # fmt: skip
            if verdict == "decided":
                decided.add(claim)
        look = {"look": k + 1, "seeds": n, "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "train_s": round(train_s, 1),
                "verdicts": {c: v for c, (v, _) in tested.items()},
                "levels": {c: level for c, (_, level) in tested.items()}}  # fmt: skip
        looks.append(look)
        for name in needed:
            _append_look(runs[name].path, look)
        log(f"look {k + 1} ({n} seeds per run): {_look_line(tested)}")
        if all(rec["verdict"] != "open" for rec in claims.values()):
            break
    return {
        "design": {"looks": list(design.looks), "alpha": design.alpha,
                   "levels": list(design.levels), "futility": design.futility,
                   "futility_from": design.futility_from, "gamma": design.gamma},
        "looks": looks,
        "claims": claims,
        "stopped": stopped,
        "seconds": round(time.perf_counter() - start, 1),
    }  # fmt: skip


def _look_line(tested: dict[str, tuple[str, float]]) -> str:
    """What a look found: each claim's word, or for a family of more than four the counts,
    naming the claims decided."""
    if len(tested) <= 4:
        return "; ".join(f"{c} {WORDS[v]}" for c, (v, _) in tested.items())
    counts = [(w, [c for c, (v, _) in tested.items() if v == w]) for w in WORDS]
    return "; ".join(
        f"{len(cs)} {WORDS[w]}" + (f" ({', '.join(cs)})" if w == "decided" else "")
        for w, cs in counts
        if cs
    )


def pair_reader(names: list[str]) -> Reader:
    """The claims of ``compare --until-decided``: every pair's ``final`` and ``regret``
    comparison (``compare_runs``), named ``"A vs B: metric"``."""

    def read(merged: dict[str, RunResult]) -> dict[str, Reading]:
        present = [name for name in names if name in merged]
        data = compare_runs([merged[name] for name in present], present)
        out = {}
        for pair in data["pairs"]:
            for metric in SEQUENTIAL_METRICS:
                t = pair["tests"].get(metric)
                if t is not None:
                    out[f"{pair['a']} vs {pair['b']}: {metric}"] = Reading(
                        t["p"], int(t["direction"]), (pair["a"], pair["b"]), {"metric": metric}
                    )
        return out

    return read


def compare_until_decided(
    paths: list[str | Path],
    names: list[str] | None,
    design: Design,
    train: Trainer,
    log: Callable[[str], None] = print,
    budget: float | None = None,
) -> dict:
    """``compare RUN ... --until-decided``: the runs at ``paths`` (named ``names``, else by
    their folders), their pairs' final performance and regret as the family."""
    names = names or [Path(p).name for p in paths]
    if len(set(names)) != len(names):
        raise ConfigError("--until-decided: give the runs distinct names (--names)")
    runs = {name: load_run(p, params=False) for name, p in zip(names, paths)}
    return until_decided(runs, pair_reader(names), design, train, log=log, budget=budget)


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


__all__ = [
    "Reading",
    "combined",
    "compare_until_decided",
    "extensions",
    "format_until_decided",
    "pair_reader",
    "until_decided",
]
