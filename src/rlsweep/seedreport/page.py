"""The seed report's analysis: the results table, the verdicts on the seed's conclusions,
the figures and the HTML page (``templates/report.html.j2``), from finished runs.

It reads runs and never trains: ``rlsweep.seedreport.report`` (``rlsweep report``) and
``rlsweep.seedreport.study`` (``rlsweep study``) train what is missing and call ``write_report``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import jinja2
import markupsafe
import numpy as np
import plotly.offline

from rlsweep.analysis import compare, stats
from rlsweep.analysis.plots import colour_for, plot_runs
from rlsweep.config import BaseConfig
from rlsweep.envs import task_info
from rlsweep.run_folder import machine_info, package_versions
from rlsweep.seedreport import claims as claims_mod
from rlsweep.storage import atomic_write

ENV_PREFIX = claims_mod.ENV_PREFIX


@dataclass
class Experiment:
    name: str  # preset name, e.g. "cartpole-dqn-mean"
    config: BaseConfig

    @property
    def family(self) -> str:
        return self.config.algorithm.family(self.config)


PRECISION_TEXT = {
    "fp32": "float32 matrix products",
    "bf16": "bfloat16 matrix products (float32 accumulation)",
}


# ------------------------------------------------------------------------------------------
# Analysis
# ------------------------------------------------------------------------------------------


def experiment_row(name: str, run) -> dict[str, Any]:
    """The numbers of one results-table row (diverged seeds left out and named)."""
    m = compare.run_metrics(run, name)
    s = run.summary
    reached = [t for t in m.threshold_episodes if t is not None]
    n = len(m.seeds)

    def sd(x):
        return float(np.std(x, ddof=1)) if x is not None and len(x) > 1 else math.nan

    row = {
        "name": name,
        "variant": run.config.variant,
        "env": run.config.env,
        "seeds": n,
        "diverged": m.diverged,
        "n_last": m.n_last,
        "last_mean": float(m.final.mean()) if n else math.nan,
        "last_std": sd(m.final),
        "last_ci": stats.mean_ci(m.final) or (math.nan, math.nan),
        "iqm": m.iqm,
        "regret_mean": float(m.regret.mean()) if m.regret is not None and n else math.nan,
        "regret_std": sd(m.regret),
        "threshold": m.threshold,
        "window": m.window,
        "threshold_episodes": m.threshold_episodes,
        "reached": len(reached),
        "threshold_median": float(np.median(reached)) if reached else None,
        "eval_mean": (s.get("eval") or {}).get("mean_return"),
        "eval_std": (s.get("eval") or {}).get("std_return"),
        "eval_episodes": (s.get("eval") or {}).get("episodes_per_seed"),
        "wall_time_s": s.get("wall_time_s"),
        "train_time_s": s.get("train_time_s"),
        "steps_per_s": (s.get("program") or {}).get("env_steps_per_s", s.get("env_steps_per_s")),
        "program_runs": len((s.get("program") or {}).get("runs", [name])),
        "engine_path": s.get("engine_path"),
        "precision": run.config.precision,
    }
    return row


def check_claims(runs: dict[str, Any]) -> list[dict[str, Any]]:
    """The seed's conclusions (``claims.SEED_CLAIMS``), tested as one family."""
    return claims_mod.evaluate(claims_mod.SEED_CLAIMS, runs)


# ------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------

FIGURES = [
    (
        "cartpole-dqn",
        "Figure 1: Dueling DQN, mean (Type-1) vs max (Type-2), CartPole-v1",
        ["cartpole-dqn-mean", "cartpole-dqn-max"],
    ),
    (
        "acrobot-dqn",
        "Figure 2: Dueling DQN, mean (Type-1) vs max (Type-2), Acrobot-v1",
        ["acrobot-dqn-mean", "acrobot-dqn-max"],
    ),
    (
        "cartpole-reinforce",
        "Figure 3: REINFORCE with and without the TD(0) baseline, CartPole-v1",
        ["cartpole-reinforce", "cartpole-reinforce-td0"],
    ),
    (
        "acrobot-reinforce",
        "Figure 4: REINFORCE with and without the TD(0) baseline, Acrobot-v1",
        ["acrobot-reinforce", "acrobot-reinforce-td0"],
    ),
]


# ``report --controls``: per task, both aggregations at each preset's hyperparameters
# (solid: the mean preset's, dashed: the max preset's), drawn where the controls ran
CONTROL_FIGURES = [
    (
        f"{prefix}-dqn-controls",
        f"Figure {k}c: Dueling DQN, mean vs max at fixed hyperparameters, {env}",
        [f"{prefix}-dqn-mean", f"{prefix}-dqn-max-on-mean-hp",
         f"{prefix}-dqn-mean-on-max-hp", f"{prefix}-dqn-max"],
        ["mean, the mean preset's values", "max, the mean preset's values",
         "mean, the max preset's values", "max, the max preset's values"],
    )
    for k, (prefix, env) in enumerate((("cartpole", "CartPole-v1"), ("acrobot", "Acrobot-v1")), 1)
]  # fmt: skip


def write_report(
    out: Path,
    experiments: list[Experiment],
    runs: dict[str, Any],
    *,
    band: str = "std",
    meta: dict | None = None,
    sweeps: list[dict[str, Any]] | None = None,
    study: dict[str, Any] | None = None,
    sequential: dict[str, Any] | None = None,
) -> Path:
    """Figures (PNG) and ``index.html`` from finished runs (and the sweeps' sections,
    ``rlsweep.seedreport.report.sweep_section`` of each tune folder, if given).

    ``study`` (``rlsweep study``): ``{"sweeps": ..., "picks": ...}`` from
    ``rlsweep.seedreport.study``; the runs then also hold each preset's pick as ``<name>-tuned``,
    drawn in figures of their own and checked against the seed's conclusions too.

    ``sequential`` (``report --until-decided``): ``analysis.until_decided``'s record; the
    runs then hold every seed trained, and the claims' rows are its verdicts."""
    out = Path(out)
    fig_dir = out / "figures"
    figures = []
    for suffix, note in [("", "")] + ([("-tuned", ", the study's picks")] if study else []):
        for slug, caption, names in FIGURES:
            chosen = [runs[n + suffix] for n in names if n + suffix in runs]
            if not chosen:
                continue
            caption += note
            path = fig_dir / f"{slug}{suffix}.png"
            env = chosen[0].config.env
            plot_runs(
                chosen,
                path,
                title=caption.split(": ", 1)[1],
                band=band,
                threshold=task_info(env).threshold,
            )
            figures.append(
                {
                    "file": f"figures/{slug}{suffix}.png",
                    "caption": caption,
                    "runs": [n + suffix for n in names],
                }
            )
    for slug, caption, names, labels in CONTROL_FIGURES:
        if not all(n in runs for n in names):
            continue
        chosen = [runs[n] for n in names]
        plot_runs(
            chosen,
            fig_dir / f"{slug}.png",
            title=caption.split(": ", 1)[1],
            labels=labels,
            styles=["-", "-", "--", "--"],
            band=band,
            threshold=task_info(chosen[0].config.env).threshold,
        )
        figures.append({"file": f"figures/{slug}.png", "caption": caption, "runs": names})
    rows = [experiment_row(ex.name, runs[ex.name]) for ex in experiments if ex.name in runs]
    claims = check_claims(runs)
    if sequential is not None:
        claims = claims_mod.sequential_rows(sequential, claims)
    sweep_info = list(sweeps or [])
    if study is not None:
        tuned = {n[: -len("-tuned")]: r for n, r in runs.items() if n.endswith("-tuned")}
        study = {**study, "claims": check_claims(tuned)}

        atomic_write(fig_dir / "plotly.min.js", plotly.offline.get_plotlyjs())
    page = render_html(
        sweep_info,
        experiments,
        runs,
        rows,
        claims,
        figures,
        band=band,
        meta=meta or {},
        versions=package_versions(),
        machine=machine_info(),
        study_info=study,
        sequential=sequential,
    )
    data = {
        "rows": rows,
        "claims": claims,
        "family": claims_mod.family_summary(claims),
        "figures": figures,
        "band": band,
        "sweeps": sweep_info,
        "meta": meta or {},
    }
    if sequential is not None:  # the rows above carry each claim's looks
        data["sequential"] = {k: v for k, v in sequential.items() if k != "claims"}
    if study is not None:
        data["study"] = {
            **study,
            "sweeps": [{k: v for k, v in st.items() if k != "plotly"} for st in study["sweeps"]],
        }
    atomic_write(out / "report.json", json.dumps(data, indent=2, default=_json_default) + "\n")
    atomic_write(out / "index.html", page)
    return out / "index.html"


def lead_sentence(family: dict, seeds: int, training_s: float | None) -> str:
    """The page's first sentence: how many of the claims' rows these seeds could decide,
    and what more seeds would take."""
    m, k, d = family["tested"], family["decidable"], family["decided"]
    if not family["rows"]:
        return "No claim of the seed can be checked with the runs selected."
    out = (
        f"{d} of the seed's {family['rows']} claim rows are decided at {seeds} seeds per run, "
        f"and {k} could have been: tested as one family of {m}, a row needs p below "
        f"{family['first_step']:.2g} at Holm's first step"
    )
    if seeds >= 2:
        out += f", and an exact test of {seeds} against {seeds} seeds cannot go below " + (
            f"{stats.smallest_p(seeds, seeds):.2g}"
        )
    if family["too_few"]:
        out += f"; {family['too_few']} rows' tests (sign, binomial) need at least 6 seeds"
    needed = family["seeds_needed"]
    if needed:
        mid = needed[len(needed) // 2]
        out += f". The median row would detect the effect it observed at {mid} seeds per run"
        if training_s and seeds:
            out += (
                f" (--seeds {mid}: about {training_s * mid / seeds / 60:,.0f} min of training "
                "on this machine, the runs' time scaled by the seeds)"
            )
    return out + "."


SEQUENTIAL_WORDS = {"decided": "decided", "futile": "stopped undecided", "open": "open"}


def _look(look: dict) -> str:
    """One look of a claim's row: '10 seeds, p 0.16 > 0.0016, stopped undecided'."""
    if look["p"] is None:
        out = f"{look['seeds']} seeds, too few for its test"
    else:
        sign = "≤" if look["verdict"] == "decided" else ">"
        out = f"{look['seeds']} seeds, p {look['p']:.2g} {sign} {look['level']:.2g}"
    return out + ("" if look["verdict"] == "open" else f", {SEQUENTIAL_WORDS[look['verdict']]}")


def sequential_lead(record: dict, claims: list[dict], runs: dict) -> str:
    """The page's first sentence after ``report --until-decided``: what the looks
    decided, what stayed undecided, and the seeds it took against a fixed design."""
    looks = record["design"]["looks"]
    rows = [c for c in claims if c.get("outcome")]
    decided = sum(c["outcome"] == "decided" for c in rows)
    futile = sum(c["outcome"] == "futile" for c in rows)
    still = sum(c["outcome"] == "open" for c in rows)
    used = sum(len(r.seeds) for r in runs.values())
    fixed = looks[-1] * len(runs)
    out = (
        f"{decided} of the seed's {len(rows)} claim rows are decided, with seeds added look "
        f"by look ({', '.join(map(str, looks))} seeds per run) only to the runs an open row "
        f"still read, and a {record['design']['alpha']:.0%} family-wise error rate over every "
        "look and row"
    )
    if futile:
        out += f"; {futile} stopped undecided (futility, or the last look)"
    if still:
        out += f"; {still} still open where --budget stopped the looks"
    out += (
        f". The runs trained {used} seeds in all, against {fixed} for a fixed "
        f"{looks[-1]} seeds per run"
    )
    walls = [r.summary.get("wall_time_s") for r in runs.values()]
    if walls and None not in walls:  # the runs' own, whether trained now or reused
        out += f"; their training took {sum(walls) / 60:,.1f} min on this machine"
    return out + "."


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(type(x).__name__)


def _num(x, fmt="{:.1f}") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if isinstance(x, float) and math.isinf(x):
        return "∞" if x > 0 else "−∞"
    return fmt.format(x)


TEMPLATES = Path(__file__).parent / "templates"


def render_html(
    sweeps, experiments, runs, rows, claims, figures, *, band, meta, versions, machine,
    study_info=None, sequential=None,
) -> str:  # fmt: skip
    """``index.html`` from ``templates/report.html.j2`` (Jinja2, autoescaped): the numbers
    are formatted here, the page's structure and text live in the template."""

    first = next(iter(runs.values())) if runs else None
    cfg = first.config if first is not None else None

    def claim(c):
        fmt = "{:.3f}" if abs(c["estimate"] or 0) < 10 else "{:,.0f}"
        ci = c["ci"]
        value = _num(c["estimate"], fmt) + (
            f" [{_num(ci[0], fmt)}, {_num(ci[1], fmt)}]" if ci else ""
        )
        power = []
        if c.get("floor") is not None and not c.get("decidable", True):
            power.append(
                f"its test cannot reach p < {c['first_step']:.2g} at these seeds "
                f"(smallest p {c['floor']:.2g})"
            )
        if c.get("mde") is not None:
            power.append(f"could detect ≥ {_num(c['mde'], '{:,.3g}')}")
        if c.get("seeds_needed") is not None:
            power.append(f"{c['seeds_needed']} seeds per run would detect the observed effect")
        trail = "; ".join(map(_look, c.get("looks", [])))
        if trail:
            trail = f"looks at {trail}"
        return {
            **c,
            "trail": trail,
            "level": _num(c.get("level"), "{:.2g}"),
            "value": value,
            "p": _num(c["p"], "{:.3g}"),
            "p_holm": _num(c.get("p_holm"), "{:.3g}"),
            "q_bh": _num(c.get("q_bh"), "{:.3g}"),
            "power": "; ".join(power),
            "note": c.get("note", ""),
            "seeds": " vs ".join(str(k) for k in c["n"]),
            "cls": c["verdict"].split(" ")[0].replace("too", "few"),
        }

    def row(k, r):
        threshold = (
            f"{_num(r['threshold_median'], '{:.0f}')} ({r['reached']}/{r['seeds']} reached)"
            if r["reached"]
            else f"not reached (0/{r['seeds']})"
        )
        return {
            **r,
            "swatch": colour_for(r["variant"], k),
            "last": f"{_num(r['last_mean'])} ± {_num(r['last_std'])} "
            f"[{_num(r['last_ci'][0])}, {_num(r['last_ci'][1])}]",
            "iqm": _num(r["iqm"]),
            "regret": f"{_num(r['regret_mean'], '{:,.0f}')} ± {_num(r['regret_std'], '{:,.0f}')}",
            "threshold": threshold,
            "eval": f"{_num(r['eval_mean'])} ± {_num(r['eval_std'])}"
            if r["eval_mean"] is not None
            else "–",
            "wall": _num(r["wall_time_s"], "{:.0f} s"),
            "steps": _num(r["steps_per_s"], "{:,.0f}"),
        }

    def study(st):
        best = ", ".join(
            f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
            for k, v in st["best_params"].items()
        )
        return {**st, "best": best, "best_value": f"{st['best_value']:,.0f}"}

    def pick(st):
        def show(v):
            return f"{v:.4g}" if isinstance(v, float) else str(v)

        params = [
            {"name": k, "seed": show(st["seed_params"].get(k)), "pick": show(v)}
            for k, v in st["best_params"].items()
        ]
        # plotly's JSON inside a <script> element: nothing in it may close the element
        data = markupsafe.Markup(st["plotly"].replace("</", "<\\/"))
        return {**st, "params": params, "best_value": f"{st['best_value']:,.0f}", "data": data}

    def picked(c):  # a claim's row, with the pick's verdicts coloured as claims' are
        cls = {"better": "supported", "worse": "contradicted"}.get(c["verdict"], "inconclusive")
        return {**claim(c), "cls": cls}

    study_view = None
    if study_info is not None:
        study_view = {
            "sweeps": [pick(st) for st in study_info["sweeps"]],
            "picks": [picked(c) for c in study_info["picks"]],
            "claims": [claim(c) for c in study_info["claims"]],
            "note": study_info.get("note", ""),
        }
    hyper = []
    for ex in experiments:
        d = ex.config.to_dict()
        values = ", ".join(f"{k} = {v}" for k, v in d.items() if k not in ("algo", "env"))
        hyper.append({"label": ex.config.label, "name": ex.name, "settings": values})
    training = meta.get("training_time_s")
    family = claims_mod.family_summary(claims)
    seeds = sorted({len(r.seeds) for r in runs.values()})
    if sequential is not None:
        lead = sequential_lead(sequential, claims, runs)
    else:
        lead = lead_sentence(family, cfg.seeds if cfg is not None else 0, training)
    budget = ""
    if cfg is not None:
        n = f"{seeds[0]}" if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]}"
        budget = (
            f"{cfg.episodes} episodes x {n} seeds"
            + (" (seeds until decided)" if sequential is not None else "")
            + f" · {PRECISION_TEXT[cfg.precision]}"
        )
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES),
        autoescape=True,
        trim_blocks=True,
        lstrip_blocks=True,
        undefined=jinja2.StrictUndefined,
    )
    return env.get_template("report.html.j2").render(
        title="Dueling DQN and REINFORCE on CartPole-v1 and Acrobot-v1",
        budget=budget,
        now=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        note=meta.get("note") or "",
        claims=[claim(c) for c in claims],
        lead=lead,
        sequential=sequential is not None,
        decidable=family["decided"] > 0 or sequential is not None,  # else figures first
        few_seeds=seeds[0] if seeds and seeds[0] < 4 else 0,
        spread="95% t interval of the mean" if band == "ci" else "± 1 std",
        figures=figures,
        rows=[row(k, r) for k, r in enumerate(rows)],
        sweeps=[study(st) for sw in sweeps for st in sw["studies"]],
        hyperparameters=hyper,
        software=[(str(k), str(v)) for k, v in {**versions, **machine}.items()],
        training_time=f"{training:.0f} s ({meta.get('reused', 0)} runs reused"
        + (f", {meta['workers']} workers" if meta.get("workers", 1) > 1 else "")
        + ")"
        if training is not None
        else "",
        study=study_view,
    )
