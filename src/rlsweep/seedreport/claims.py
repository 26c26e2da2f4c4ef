"""Claims about runs, written as data, and their verdicts as one family.

A claim names its runs (by preset name, ``{env}`` standing for a task's prefix), the
metric and the direction it predicts, and the kind of test that measures it:

- ``pair``: run A against run B on a per-seed metric (``analysis.compare.compare_pair``);
- ``fraction``: the fraction of one run's seeds that reach the task's threshold;
- ``paired``: a per-seed paired effect of one run (the gradient-variance log ratio);
- ``interaction``: the effect of A over B on one task minus the same on another, each
  as a fraction of its task's return range;
- ``consistent``: the effect of A over B points the same way on every task.

``evaluate`` tests every claim at every task it names, then treats the rows as one family:
Holm's adjusted p-values decide the verdicts (family-wise error at most 5%), and
Benjamini-Hochberg q-values are shown beside them. An undecided row says what it could
have detected (``stats.Test.mde``) and how many seeds it would need (``seeds_needed``),
both at the level the family asks of its first step (5% divided by the rows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rlsweep.analysis import compare, stats
from rlsweep.analysis.compare import RunMetrics
from rlsweep.envs import TASKS


@dataclass(frozen=True)
class Claim:
    """One statement about runs. ``sign``: the test direction the claim predicts (+1: A
    better than B, or the effect above 0; -1: below)."""

    text: str
    kind: str  # pair | fraction | paired | interaction | consistent
    a: str  # a preset name, "{env}" for the task prefix
    b: str = ""
    metric: str = "final"
    sign: int = 1
    envs: tuple[str, ...] = ("CartPole-v1", "Acrobot-v1")
    # said on the row (what the runs differ in besides the claim); "{differs}" stands for
    # the configuration fields the two runs differ in, with their values
    note: str = ""
    secondary: tuple[str, ...] = ()  # further readings shown in the row, not tested


GRID_ENVS = ("CartPole-v1", "Acrobot-v1")  # the seed study's tasks
ENV_PREFIX = {env: TASKS[env].short for env in GRID_ENVS}  # their presets' prefixes

_TUNED_APART = (
    "The two presets were tuned apart: besides the aggregation they differ in {differs} "
    "(report --controls trains each aggregation with the other's hyperparameters)."
)
_CONTROL = "A control: the two runs differ in the aggregation alone ({hp})."

# The seed report's conclusions, each as it states it.
SEED_CLAIMS: tuple[Claim, ...] = (
    Claim("Max aggregation converges earlier than mean aggregation", "pair",
          "{env}-dqn-max", "{env}-dqn-mean", "threshold", note=_TUNED_APART),
    Claim("Max aggregation converges earlier than mean aggregation", "pair",
          "{env}-dqn-max", "{env}-dqn-mean", "regret", note=_TUNED_APART),
    # with report --controls: the aggregation at fixed hyperparameters, each preset's
    Claim("Max aggregation converges earlier than mean aggregation, at fixed "
          "hyperparameters", "pair", "{env}-dqn-max-on-mean-hp", "{env}-dqn-mean", "regret",
          note=_CONTROL.format(hp="the mean preset's tuned values")),
    Claim("Max aggregation converges earlier than mean aggregation, at fixed "
          "hyperparameters", "pair", "{env}-dqn-max", "{env}-dqn-mean-on-max-hp", "regret",
          note=_CONTROL.format(hp="the max preset's tuned values")),
    Claim("Mean aggregation also converges within 500 episodes on Acrobot-v1", "fraction",
          "{env}-dqn-mean", envs=("Acrobot-v1",)),
    Claim("The TD(0) baseline makes REINFORCE much better", "pair",
          "{env}-reinforce-td0", "{env}-reinforce", "final"),
    Claim("The TD(0) baseline makes REINFORCE much better", "pair",
          "{env}-reinforce-td0", "{env}-reinforce", "regret"),
    Claim("... especially on Acrobot-v1", "interaction",
          "{env}-reinforce-td0", "{env}-reinforce", "final",
          envs=("Acrobot-v1", "CartPole-v1")),
    Claim("The TD(0) baseline reduces the variance of the policy gradient", "paired",
          "{env}-reinforce-td0", metric="raw", sign=-1, secondary=("standardised", "snr")),
    Claim("... and leads to more stable learning", "pair",
          "{env}-reinforce-td0", "{env}-reinforce", "spread", secondary=("instability",)),
    Claim("Performance trends are consistent across both environments (DQN)", "consistent",
          "{env}-dqn-max", "{env}-dqn-mean", "regret"),
    Claim("Performance trends are consistent across both environments (REINFORCE)",
          "consistent", "{env}-reinforce-td0", "{env}-reinforce", "final"),
)  # fmt: skip

GRAD_VAR_TITLES = {
    "raw": "log(raw gradient variance with / without V)",
    "standardised": "log(variance with / without V, advantages standardised as in training)",
    "snr": "log(signal-to-noise ratio without / with V)",
}


@dataclass
class Row:
    claim: Claim
    env: str
    test: stats.Test
    detail: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    verdict_override: str | None = None  # a verdict the test alone cannot give
    note: str = ""  # the claim's note, filled in for the runs compared


def _differences(a, b, besides: tuple[str, ...] = ("aggregation",)) -> str:
    """The configuration fields two runs differ in, with their values: 'lr (0.003181 /
    0.0001773), target_update (10 / 50)'."""
    da, db = a.config.to_dict(), b.config.to_dict()
    keys = [k for k in da if k not in besides and da.get(k) != db.get(k)]
    return ", ".join(f"{k} ({da[k]} / {db.get(k)})" for k in keys) or "nothing else"


def _name(pattern: str, env: str) -> str:
    return pattern.format(env=ENV_PREFIX.get(env, env))


def _fmt_eps(ts: list[int | None]) -> str:
    return "[" + ", ".join("–" if t is None else str(t) for t in ts) + "]"


def _left_out(*ms: RunMetrics) -> str:
    out = [f"{m.name}: seeds {m.diverged} diverged, left out" for m in ms if m.diverged]
    return "; ".join(out)


def _normalised(m: RunMetrics, metric: str) -> np.ndarray | None:
    x = getattr(m, metric)
    if x is None or not m.g_range:
        return None
    scale = m.g_range * (m.budget if metric == "regret" else 1)
    return np.asarray(x) / scale


def _pair_detail(c: Claim, a: RunMetrics, b: RunMetrics, t: stats.Test) -> str:
    parts = []
    if c.metric == "threshold":
        parts.append(
            f"episodes at which the {a.window}-episode moving average first reaches "
            f"{a.threshold:g} (– never): {a.name} {_fmt_eps(a.threshold_episodes)}, "
            f"{b.name} {_fmt_eps(b.threshold_episodes)}; estimate P({a.name} first)"
        )
    else:
        parts.append(f"estimate: {a.name} minus {b.name}")
        if t.superiority is not None and math.isfinite(t.superiority):
            parts.append(f"P({a.name} seed beats {b.name} seed) = {t.superiority:.2f}")
    for key in c.secondary:
        s = compare.compare_pair(a, b, key)
        parts.append(f"{compare.METRICS[key].title}: {s.estimate:,.3g} (not tested)")
    return "; ".join(parts) + ". " + _left_out(a, b)


def _rows(c: Claim, metrics: dict[str, RunMetrics]) -> list[Row]:
    out = []
    if c.kind in ("interaction", "consistent"):
        pairs = [(metrics.get(_name(c.a, e)), metrics.get(_name(c.b, e))) for e in c.envs]
        if any(a is None or b is None for a, b in pairs):
            return []
        if c.kind == "interaction":
            groups, weights = [], []
            for k, (a, b) in enumerate(pairs):
                xa, xb = _normalised(a, c.metric), _normalised(b, c.metric)
                if xa is None or xb is None:
                    return []
                w = 1 if k == 0 else -1
                groups += [xa, xb]
                weights += [w, -w]
            metric = (
                f"{compare.METRICS[c.metric].title}, as a fraction of each task's return "
                f"range: the effect on {c.envs[0]} minus the effect on {c.envs[1]}"
            )
            t = stats.contrast(groups, weights, metric)
            detail = ", ".join(
                f"{e}: {float(ga.mean() - gb.mean()):+.3f}"
                for e, ga, gb in zip(c.envs, groups[::2], groups[1::2])
            )
            return [Row(c, "both", t, f"effects (fraction of the range): {detail}")]
        tests = [compare.compare_pair(a, b, c.metric) for a, b in pairs]
        ests = [t.estimate for t in tests]
        same = all(np.sign(e) == np.sign(ests[0]) for e in ests)
        ps = [t.p for t in tests]
        p = None if any(x is None for x in ps) else max(ps)
        note = next((t.note for t in tests if t.note), "")
        metric = f"{compare.METRICS[c.metric].title}: the sign of the effect on each task"
        t = stats.Test(
            metric,
            "both tasks' tests decided (p: the larger of the two); contradicted where they "
            "point opposite ways",
            tuple(k for t in tests for k in t.n),
            float(sum(np.sign(ests))),
            None,
            p,
            0 if p is None else (1 if same else -1),
            note,
            floor=max(x.floor for x in tests),
            power=_consistent_power(tests),
        )
        detail = "; ".join(
            f"{e}: {x.estimate:,.4g} (p = {x.p:.3g})" if x.p is not None else f"{e}: {x.note}"
            for e, x in zip(c.envs, tests)
        )
        return [Row(c, "both", t, detail, extra={"same_sign": bool(same)})]
    for env in c.envs:
        a = metrics.get(_name(c.a, env))
        if a is None:
            continue
        if c.kind == "pair":
            b = metrics.get(_name(c.b, env))
            if b is None:
                continue
            t = compare.compare_pair(a, b, c.metric)
            out.append(Row(c, env, t, _pair_detail(c, a, b, t)))
        elif c.kind == "fraction":
            k, n = sum(t is not None for t in a.threshold_episodes), len(a.seeds)
            t = stats.proportion(k, n, f"fraction of seeds reaching {a.threshold:g} within "
                                 f"{a.budget} episodes")  # fmt: skip
            row = Row(c, env, t, f"{k} of {n} seeds (episodes {_fmt_eps(a.threshold_episodes)}); "
                      "supported when significantly more than half of the seeds converge")  # fmt: skip
            if a.budget < 500:
                row.detail += f"; this run's budget is {a.budget} episodes, the claim is about 500"
                if t.direction < 0:  # a shorter run cannot contradict "within 500"
                    row.verdict_override = "inconclusive"
            out.append(row)
        elif c.kind == "paired":
            x = a.grad_var.get(c.metric)
            title = GRAD_VAR_TITLES[c.metric]
            if x is None:
                t = stats.Test(title, "", (0,), math.nan, None, None, 0,
                               "not measured (the run has no such gradient-variance probe)")  # fmt: skip
                out.append(Row(c, env, t))
                continue
            t = stats.one_sample(x, title)
            ratio = math.exp(t.estimate) if math.isfinite(t.estimate) else math.nan
            parts = [
                "frozen-policy rollouts at the probe's checkpoints, the same episodes with "
                "and without V; per seed the mean log ratio over the checkpoints; median "
                f"ratio {ratio:.2f}, seeds below 1: "
                f"{int(np.sum(x < 0))} of {len(x)}"
            ]
            for key in c.secondary:
                y = a.grad_var.get(key)
                if y is not None:
                    parts.append(f"{GRAD_VAR_TITLES[key]}: median {np.median(y):+.3f}, "
                                 f"{int(np.sum(y < 0))} of {len(y)} below 0 (not tested)")  # fmt: skip
            out.append(Row(c, env, t, "; ".join(parts) + ". " + _left_out(a)))
    return out


def claim_runs(c: Claim, env: str) -> list[str]:
    """The runs (preset names) a claim's row on ``env`` reads ("both": every task's)."""
    envs = c.envs if env == "both" else (env,)
    return [_name(x, e) for e in envs for x in (c.a, c.b) if x]


def row_key(r: Row) -> str:
    """A row's name, the same at any seeds: the claim, its metric and its task."""
    return f"{r.claim.text} [{r.claim.metric}, {r.env}]"


def _verdict(test: stats.Test, sign: int, p_adj: float | None, alpha: float) -> str:
    if test.note.startswith("too few"):
        return test.note.split(":")[0]
    if test.p is None:
        return "not tested"
    if p_adj is None or not p_adj < alpha or test.direction == 0:
        return "inconclusive"
    return "supported" if test.direction == sign else "contradicted"


def _consistent_power(tests: list[stats.Test]):
    """Both tasks' tests must decide: the seeds the harder one needs (no MDE: the row
    tests a sign on each task, not one effect)."""
    if any(t.power is None for t in tests):
        return None

    def power(alpha: float) -> tuple[float | None, int | None]:
        needed = [t.power(alpha)[1] for t in tests]
        return None, None if None in needed else max(needed)

    return power


def evaluate(
    claims: tuple[Claim, ...], runs: dict[str, Any], *, alpha: float = stats.ALPHA
) -> list[dict[str, Any]]:
    """Every claim's rows on ``runs`` (preset name -> run), as one family: JSON-ready dicts
    with the raw p, Holm's adjusted p (which decides the verdict), the BH q-value, and for
    an undecided row what it could have detected."""
    metrics = {name: compare.run_metrics(run, name) for name, run in runs.items()}
    rows = [r for c in claims for r in _rows(c, metrics)]
    for r in rows:
        r.note = r.claim.note
        if "{differs}" in r.note and r.env in ENV_PREFIX:
            a, b = runs[_name(r.claim.a, r.env)], runs[_name(r.claim.b, r.env)]
            r.note = r.note.format(differs=_differences(a, b))
    ps = [r.test.p for r in rows]
    holm, q = stats.holm(ps), stats.bh(ps)
    family = sum(p is not None for p in ps)
    first_step = alpha / max(family, 1)
    for r, p_adj in zip(rows, holm):
        if p_adj is None or not p_adj < alpha or r.test.direction == 0:
            r.test.power_at(first_step)
        else:
            r.test.mde = r.test.seeds_needed = None  # decided: nothing to add
    out = []
    for r, p_adj, q_val in zip(rows, holm, q):
        t = r.test
        verdict = r.verdict_override or _verdict(t, r.claim.sign, p_adj, alpha)
        out.append(
            {
                "claim": r.claim.text,
                "env": r.env,
                "kind": r.claim.kind,
                "key": row_key(r),
                "runs": claim_runs(r.claim, r.env),
                "sign": r.claim.sign,
                "metric": t.metric,
                "test": t.test,
                "n": list(t.n),
                "estimate": t.estimate,
                "ci": t.ci,
                "superiority": t.superiority,
                "p": t.p,
                "direction": t.direction,
                "override": r.verdict_override,
                "p_holm": p_adj,
                "q_bh": q_val,
                "verdict": verdict,
                "decidable": t.floor < first_step if t.p is not None else False,
                "floor": t.floor if t.p is not None else None,
                "first_step": first_step,
                "mde": t.mde,
                "seeds_needed": t.seeds_needed,
                "note": r.note,
                "detail": " ".join(
                    x for x in (r.detail, t.note) if x and not x.startswith("too few")
                ),
                **r.extra,
            }
        )
    return out


def family_summary(rows: list[dict[str, Any]], *, alpha: float = stats.ALPHA) -> dict:
    """How many rows the family holds, how many could be decided at these seeds (their
    test's smallest p below the first step of Holm's procedure), and how many were."""
    tested = [r for r in rows if r["p"] is not None or r["verdict"].startswith("too few")]
    m = sum(r["p"] is not None for r in rows)
    return {
        "rows": len(rows),
        "tested": m,
        "first_step": alpha / max(m, 1),
        "decidable": sum(bool(r["decidable"]) for r in rows),
        "decided": sum(r["verdict"] in ("supported", "contradicted") for r in rows),
        "too_few": len(tested) - m,
        "seeds_needed": sorted(r["seeds_needed"] for r in rows if r["seeds_needed"]),
    }


# ------------------------------------------------------------------------------------------
# Seeds until decided (``rlsweep report --until-decided``)
# ------------------------------------------------------------------------------------------


def sequential_reader(claims: tuple[Claim, ...] = SEED_CLAIMS):
    """The claims' rows as ``analysis.until_decided``'s family: each row that has a test
    (its p, or too few seeds for it yet), named by ``row_key``, reading the runs it
    compares; a row no seeds can test (a probe the runs lack) is left out."""
    from rlsweep.analysis.until_decided import Reading

    def read(merged: dict[str, Any]) -> dict[str, Reading]:
        out = {}
        for row in evaluate(claims, merged):
            if row["p"] is None and not row["verdict"].startswith("too few"):
                continue
            out[row["key"]] = Reading(row["p"], row["direction"], tuple(row["runs"]),
                                      {"row": row})  # fmt: skip
        return out

    return read


SEQUENTIAL_VERDICTS = {"futile": "inconclusive", "open": "open"}


def sequential_rows(record: dict, final: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The page's rows after ``report --until-decided``: each row of the family as it
    stood at the look that closed it (its estimate and test at those seeds), its verdict
    the design's, with its looks; ``final`` (``evaluate`` on the runs at the seeds they
    reached) gives the order and the rows outside the family."""
    out = []
    for row in final:
        rec = record["claims"].get(row["key"])
        if rec is None:
            out.append({**row, "p_holm": None, "q_bh": None})
            continue
        row = dict(rec["row"])
        outcome = rec["verdict"]
        if outcome == "decided" and row.get("override"):  # decided, but not for this claim
            row["verdict"] = row["override"]  # (a run shorter than the claim's budget)
            row["mde"] = row["seeds_needed"] = None
        elif outcome == "decided":
            row["verdict"] = "supported" if rec["direction"] == row["sign"] else "contradicted"
            row["mde"] = row["seeds_needed"] = None
        else:
            row["verdict"] = SEQUENTIAL_VERDICTS[outcome]
        row.update(p_holm=None, q_bh=None, outcome=outcome, level=rec["level"],
                   looks=rec["looks"])  # fmt: skip
        out.append(row)
    return out
