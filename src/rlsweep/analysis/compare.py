"""Compare finished runs of one task: the per-run metrics and, for every pair, a test.

``rlsweep compare RUN_A RUN_B [...]`` and the report's verdicts on the seed's claims both
use this module. It reads runs (``RunResult``, in memory or loaded from disk) and never
trains. Seeds that diverged are left out of every statistic and named.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import numpy as np

from rlsweep.analysis import stats
from rlsweep.config import ConfigError
from rlsweep.envs import task_info

# the probe's columns (REINFORCE + TD(0)): (with V, without V) for each reading
GRAD_VAR_KEYS = {
    "raw": ("diagnostics/grad_var_raw_baseline", "diagnostics/grad_var_raw_no_baseline"),
    "standardised": ("diagnostics/grad_var_baseline", "diagnostics/grad_var_no_baseline"),
    # the signal-to-noise ratio, inverted so that below 0 reads "better with V" as well
    "snr": ("diagnostics/grad_snr_raw_no_baseline", "diagnostics/grad_snr_raw_baseline"),
}


@dataclass(frozen=True)
class Metric:
    key: str
    title: str
    higher_is_better: bool
    word_better: str  # "higher", "lower", "earlier"
    word_worse: str


METRICS = {
    "final": Metric("final", "final performance (mean return, last 100 episodes)", True,
                    "higher final performance", "lower final performance"),
    "regret": Metric("regret", "regret (sum of G_max - G_e over training)", False,
                     "lower regret", "higher regret"),
    "threshold": Metric("threshold", "episodes to the threshold (censored at the budget)",
                        False, "reaches the threshold earlier", "reaches the threshold later"),
    "spread": Metric("spread", "spread across seeds (mean |return - the run's median curve|, "
                     "as a fraction of the task's return range)", False,
                     "learns more consistently across seeds",
                     "learns less consistently across seeds"),
    "instability": Metric("instability", "within-seed jumps (RMS of returns around their "
                          f"{stats.STABILITY_WINDOW}-episode moving average)", False,
                          "jumps less within a seed", "jumps more within a seed"),
}  # fmt: skip


@dataclass
class RunMetrics:
    """Per-seed metrics of one run, over its non-diverged seeds."""

    name: str
    env: str
    budget: int
    seeds: list[int]  # the seeds the metrics are over
    diverged: list[int]  # the seeds left out
    n_last: int
    window: int
    threshold: float
    final: np.ndarray
    regret: np.ndarray | None
    threshold_episodes: list[int | None] | None  # None: the task has no known threshold
    instability: np.ndarray
    iqm: float
    spread: np.ndarray | None = None  # per seed, ``stats.spread``, over the task's range
    # per seed, where the run measured it: the mean over the probe's checkpoints of
    # log(with V / without V), for each reading of ``GRAD_VAR_KEYS``
    grad_var: dict[str, np.ndarray] = field(default_factory=dict)
    g_range: float | None = None  # the task's G_max - G_min (normalises across tasks)
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        n = len(self.seeds)
        known = self.threshold_episodes is not None
        reached = [t for t in self.threshold_episodes or [] if t is not None]

        def ms(x):
            if x is None or not len(x):
                return None
            return {
                "mean": float(np.mean(x)),
                "std_ddof1": float(np.std(x, ddof=1)) if len(x) > 1 else None,
                "ci95_t": stats.mean_ci(x),
            }

        return {
            "name": self.name,
            "env": self.env,
            "episodes": self.budget,
            "seeds": self.seeds,
            "diverged_seeds": self.diverged,
            "final": ms(self.final),
            "iqm_last": self.iqm,
            "regret": ms(self.regret),
            "threshold": {
                "value": self.threshold,
                "window": self.window,
                "reached": len(reached) if known else None,
                "of": n,
                "episodes": self.threshold_episodes,
                "median_of_reached": float(np.median(reached)) if reached else None,
            },
            "spread": ms(self.spread),
            "instability": ms(self.instability),
            "grad_var_log_ratio": {k: ms(v) for k, v in self.grad_var.items()},
        }


def valid_seeds(run) -> np.ndarray:
    """Seeds to use: not diverged, with every episode of the budget recorded."""
    n = len(run.seeds)
    ok = ~np.asarray(run.diverged, bool) if len(run.diverged) else np.ones(n, bool)
    return ok & np.all(np.isfinite(run.returns), axis=1)


def run_metrics(run, name: str | None = None) -> RunMetrics:
    info = task_info(run.config.env)
    ok = valid_seeds(run)
    returns = np.asarray(run.returns, np.float64)[ok]
    budget = run.config.episodes
    n_last = min(100, budget)
    window = min(100, budget)
    grad_var = {}
    for reading, keys in GRAD_VAR_KEYS.items():
        if not all(k in run.metrics for k in keys):
            continue
        num, den = (np.asarray(run.metrics[k], np.float64)[ok] for k in keys)
        with np.errstate(divide="ignore", invalid="ignore"):
            lr = np.log(num) - np.log(den)
        lr = np.where(np.isfinite(lr), lr, np.nan)
        if len(lr) and np.isfinite(lr).any(axis=1).all():
            grad_var[reading] = np.nanmean(lr, axis=1)  # mean over each seed's checkpoints
    g_range = info.g_max - info.g_min if info.g_max is not None and info.g_min is not None else None
    return RunMetrics(
        name=name or (run.path.name if getattr(run, "path", None) else run.config.label),
        env=run.config.env,
        budget=budget,
        seeds=[s for s, k in zip(run.seeds, ok) if k],
        diverged=[s for s, k in zip(run.seeds, ok) if not k],
        n_last=n_last,
        window=window,
        threshold=info.threshold,
        final=stats.last_mean(returns, n_last) if len(returns) else np.zeros(0),
        regret=stats.regret(returns, info.g_max) if info.g_max is not None else None,
        threshold_episodes=None
        if info.threshold is None
        else [stats.threshold_episode(r, info.threshold, window) for r in returns],
        instability=stats.instability(returns) if len(returns) else np.zeros(0),
        iqm=stats.iqm(returns[:, -n_last:]) if len(returns) else math.nan,
        spread=stats.spread(returns) / g_range if g_range and len(returns) else None,
        grad_var=grad_var,
        g_range=g_range,
    )


def compare_pair(a: RunMetrics, b: RunMetrics, metric: str, *, rng: int = 0) -> stats.Test:
    """The test of one metric between two runs. Positive direction: ``a`` is better."""
    m = METRICS[metric]
    if metric == "threshold":
        t = stats.compare_censored(
            a.threshold_episodes, b.threshold_episodes, a.budget, m.title, rng=rng
        )
        return t  # its estimate is P(a earlier): positive direction is already "a better"
    x, y = getattr(a, metric), getattr(b, metric)
    if x is None or y is None:
        return stats.Test(m.title, "", (0, 0), math.nan, None, None, 0, "not defined here")
    t = stats.compare_means(x, y, m.title, rng=rng)
    if not m.higher_is_better:  # "better" is lower: the direction and P(A better) flip
        t.direction = -t.direction
        if t.superiority is not None:
            t.superiority = 1.0 - t.superiority
    return t


def reading(test: stats.Test, a: str, b: str, metric: str) -> str:
    """The plain sentence for one test."""
    m = METRICS[metric]
    if test.note.startswith("too few") or test.p is None:
        return test.note or "no test"
    n = "/".join(str(k) for k in test.n)
    if test.direction > 0:
        return f"{a} {_verb(m.word_better)} than {b} (p = {test.p:.3g})"
    if test.direction < 0:
        return f"{a} {_verb(m.word_worse)} than {b} (p = {test.p:.3g})"
    return f"no difference detected at {n} seeds (p = {test.p:.3g}){power_note(test)}"


def power_note(test: stats.Test, fmt: str = "{:,.3g}") -> str:
    """'; could detect >= X; N seeds per run would detect the observed effect'."""
    out = ""
    if test.mde is not None:
        out += f"; could detect >= {fmt.format(test.mde)} (80% power)"
    if test.seeds_needed is not None:
        out += f"; {test.seeds_needed} seeds per run would detect the observed one"
    elif test.power is not None and test.p is not None and not test.decided and test.estimate:
        out += f"; not even {stats.MAX_SEEDS:,} seeds per run would detect the observed one"
    return out


def _verb(phrase: str) -> str:
    return phrase if phrase.startswith(("reaches", "learns", "jumps")) else "has " + phrase


EQUIVALENCE_METRICS = ("final", "regret")


def equivalence_pair(a: RunMetrics, b: RunMetrics, metric: str, relative: float) -> stats.Test:
    """TOST of ``metric`` between two runs, the margin ``relative`` times the first run's
    mean (``|mean(a)|``): "the two differ by less than 10%" for ``relative = 0.1``."""
    x, y = getattr(a, metric), getattr(b, metric)
    if x is None or y is None or not len(x):
        return stats.Test(METRICS[metric].title, "TOST", (0, 0), math.nan, None, None, 0,
                          "not available for this task")  # fmt: skip
    margin = relative * abs(float(np.mean(x)))
    return stats.equivalence(x, y, margin, METRICS[metric].title)


def compare_runs(
    runs: list, names: list[str] | None = None, equivalence: float | None = None
) -> dict[str, Any]:
    """Per-run metrics and every pairwise test of ``runs`` (one task). JSON-ready.
    ``equivalence``: also a TOST of final performance and regret for every pair, with the
    margin this fraction of the first run's mean (``rlsweep compare --equivalence``)."""
    if len(runs) < 2:
        raise ConfigError("compare: give at least two runs")
    envs = {r.config.env for r in runs}
    if len(envs) > 1:
        raise ConfigError(f"compare: runs of different tasks ({', '.join(sorted(envs))})")
    names = names or [r.path.name if r.path else r.config.label for r in runs]
    ms = [run_metrics(r, n) for r, n in zip(runs, names)]
    budgets = {m.budget for m in ms}
    if len(budgets) > 1:
        raise ConfigError(
            f"compare: runs of different episode budgets ({sorted(budgets)}); regret and "
            "time to threshold are only comparable on the same budget"
        )
    pairs = []
    for a, b in combinations(ms, 2):
        tests = {}
        for key in METRICS:
            if key == "regret" and a.regret is None:
                continue  # no known G_max (the table says so)
            if key == "threshold" and a.threshold_episodes is None:
                continue  # no known threshold
            t = compare_pair(a, b, key)
            if not t.decided:
                t.power_at(stats.ALPHA)
            tests[key] = {**t.to_dict(), "reading": reading(t, a.name, b.name, key)}
        pair = {"a": a.name, "b": b.name, "tests": tests}
        if equivalence is not None:
            pair["equivalence"] = {}
            for key in EQUIVALENCE_METRICS:
                t = equivalence_pair(a, b, key, equivalence)
                pair["equivalence"][key] = {**t.to_dict(), "relative_margin": equivalence}
        pairs.append(pair)
    return {"env": ms[0].env, "alpha": stats.ALPHA, "runs": [m.summary() for m in ms],
            "pairs": pairs}  # fmt: skip


def format_comparison(data: dict[str, Any]) -> str:
    """The table ``rlsweep compare`` prints."""
    lines = [f"task {data['env']}; intervals 95%, tests two-sided at {data['alpha']:g}", ""]

    def f(x, fmt="{:.1f}"):
        return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)

    def ci(c, fmt="{:.1f}"):
        return "" if not c else f" [{f(c[0], fmt)}, {f(c[1], fmt)}]"

    head = f"{'run':<34} {'seeds':>5} {'final ± std':>16} {'regret ± std':>20} {'threshold':>12}"
    lines += [head, "-" * len(head)]
    first = data["runs"][0] if data["runs"] else None
    unknown = [
        (what, flag)
        for what, flag, missing in (
            (
                "best return G_max (so no regret)",
                "--return-range WORST BEST",
                first is not None and first["regret"] is None,
            ),
            (
                "threshold (so no time to it)",
                "--threshold RETURN",
                first is not None and first["threshold"]["reached"] is None,
            ),
        )
        if missing
    ]
    for r in data["runs"]:
        fin, reg, thr = r["final"] or {}, r["regret"] or {}, r["threshold"]
        reached = "–" if thr["reached"] is None else f"{thr['reached']}/{thr['of']} reached"
        lines.append(
            f"{r['name'][:34]:<34} {len(r['seeds']):>5} "
            f"{f(fin.get('mean')) + ' ± ' + f(fin.get('std_ddof1')):>16} "
            f"{f(reg.get('mean'), '{:,.0f}') + ' ± ' + f(reg.get('std_ddof1'), '{:,.0f}'):>20} "
            f"{reached:>12}"
        )
        if r["diverged_seeds"]:
            lines.append(f"{'':<4}diverged seeds left out: {r['diverged_seeds']}")
    if unknown:
        lines.append(
            f"{data['env']} has no known "
            + " and no known ".join(w for w, _ in unknown)
            + "; give "
            + " and ".join(f for _, f in unknown)
        )
    for p in data["pairs"]:
        lines += ["", f"{p['a']}  vs  {p['b']}"]
        for key, t in p["tests"].items():
            fmt = "{:.3f}" if key == "threshold" else "{:,.1f}"
            est = f(t["estimate"], fmt) + ci(t["ci"], fmt)
            lines.append(f"  {key:<12} {est:>34}  {t['reading']}")
        for key, t in p.get("equivalence", {}).items():
            est = f(t["estimate"], "{:,.1f}") + ci(t["ci"], "{:,.1f}")
            pct = f"{100 * t['relative_margin']:g}%"
            verdict = (
                f"equivalent: differ by less than {pct} (TOST p = {t['p']:.3g})"
                if t["direction"] == 1
                else f"equivalence within {pct} not shown"
                + ("" if t["p"] is None else f" (TOST p = {t['p']:.3g})")
                + (f"; {t['note']}" if t["p"] is None else "")
            )
            lines.append(f"  {key + ' ≈':<12} {est:>34}  {verdict}")
    lines += [
        "",
        "final, regret, spread, instability: difference of means (first run minus second) "
        "with Welch's 95% interval; a difference is read only when Welch's t test and the "
        "studentised permutation test of P(first > second) both reject at 5% (p: the larger "
        "of the two). threshold: P(first run reaches it earlier), unreached seeds censored "
        "at the budget, studentised permutation test. 'could detect': the smallest "
        "difference found 80% of the time at these seeds, and the seeds per run that would "
        "find the observed one. docs/statistics.md explains each.",
    ]
    if any("equivalence" in p for p in data["pairs"]):
        lines.append(
            "≈: equivalence (TOST), two one-sided permutation tests of Welch's t at the "
            "margin ± the given fraction of the first run's mean; its interval is the 90% "
            "one, inside the margins when equivalence is shown."
        )
    return "\n".join(lines)
