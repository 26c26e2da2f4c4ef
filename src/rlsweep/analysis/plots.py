"""Figures. Plain Matplotlib on plain arrays (no JAX, no trace)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rlsweep.analysis.stats import mean_std, t_band
from rlsweep.envs import task_info
from rlsweep.storage import atomic_path

# One colour per variant, the same in every figure.
VARIANT_COLOURS = {
    "DQN (mean)": "#1f77b4",
    "DQN (max)": "#d62728",
    "REINFORCE": "#2ca02c",
    "REINFORCE + TD(0) baseline": "#9467bd",
    "PPO": "#ff7f0e",
}
_FALLBACK = ["#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f"]


def colour_for(variant: str, index: int) -> str:
    return VARIANT_COLOURS.get(variant, _FALLBACK[index % len(_FALLBACK)])


def _valid_returns(run, steps: bool = False):
    """[S, E'] returns of the non-diverged seeds, over the episodes all of them finished
    (``steps``: and their end steps, ``(returns, end_steps)``)."""
    done = [int(p["episodes_done"]) for p in run.summary.get("per_seed", [])] or [
        run.returns.shape[1]
    ] * run.returns.shape[0]
    keep = [i for i in range(run.returns.shape[0]) if not (len(run.diverged) and run.diverged[i])]
    if not keep:
        return (np.zeros((0, 0)),) * 2 if steps else np.zeros((0, 0))
    n = min(done[i] for i in keep)
    returns = np.asarray(run.returns)[keep, :n]
    return (returns, np.asarray(run.end_steps)[keep, :n]) if steps else returns


def on_steps(returns: np.ndarray, end_steps: np.ndarray, points: int = 200):
    """Per seed, the return against environment steps: each seed's curve (the return of
    an episode at the step it ended) linearly interpolated onto one grid, from the step by
    which every seed has ended an episode to the step by which the first seed stopped.
    Returns ``(grid, [S, points])``; how agents that learn per step (PPO) and per episode
    (DQN, REINFORCE) compare sample for sample."""
    lo, hi = end_steps[:, 0].max(), end_steps[:, -1].min()
    grid = np.linspace(lo, max(hi, lo), points)
    return grid, np.stack([np.interp(grid, e, r) for e, r in zip(end_steps, returns)])


def plot_runs(
    runs: Sequence,
    out: str | Path,
    *,
    title: str | None = None,
    labels: Sequence[str] | None = None,
    smooth: int = 1,
    band: str = "std",
    threshold: float | None = None,
    x: str = "episode",
    styles: Sequence[str] | None = None,
) -> Path:
    """Return against episode (``x="steps"``: against environment steps, ``on_steps``):
    mean across seeds with a shaded band, one line per run.

    ``band="std"``: +/- 1 std across seeds (ddof=1); ``band="ci"``: 95% Student t
    interval of the mean over seeds, per episode. ``threshold`` draws the task's "solved" level as a dashed line.
    ``styles``: a Matplotlib line style per run (runs of one variant told apart).
    """
    import matplotlib  # a run trains without matplotlib; it loads with the first figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # as matplotlib

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    for k, run in enumerate(runs):
        r, ends = _valid_returns(run, steps=True)
        if r.size == 0:
            continue
        if smooth > 1:
            kernel = np.ones(smooth) / smooth
            r = np.stack([np.convolve(row, kernel, mode="valid") for row in r])
            ends = ends[:, smooth - 1 :]
        if x == "steps":
            xs, r = on_steps(r, ends)
        else:
            xs = np.arange(1, r.shape[1] + 1) + (smooth - 1)
        mean, std = mean_std(r)
        lo, hi = t_band(r) if band == "ci" else (mean - std, mean + std)
        multi_env = len({rr.config.env for rr in runs}) > 1
        label = labels[k] if labels else (run.config.label if multi_env else run.config.variant)
        n_div = int(np.sum(run.diverged)) if len(run.diverged) else 0
        label += f" (n={r.shape[0]} seeds" + (f", {n_div} diverged)" if n_div else ")")
        colour = colour_for(run.config.variant, k)
        ls = styles[k] if styles else "-"
        ax.plot(xs, mean, color=colour, lw=1.6, ls=ls, label=label)
        ax.fill_between(xs, lo, hi, color=colour, alpha=0.2, lw=0)
    if threshold is not None:
        ax.axhline(threshold, color="#555555", lw=1, ls="--", alpha=0.7)
        ax.annotate(
            f"threshold {threshold:g}",
            xy=(1, threshold),
            xycoords=("axes fraction", "data"),
            xytext=(-4, 4),
            textcoords="offset points",
            ha="right",
            fontsize=8,
            color="#555555",
        )

    info = task_info(runs[0].config.env) if runs else None
    if info is not None and info.g_min is not None and info.g_max is not None:
        pad = 0.04 * (info.g_max - info.g_min)  # the band may not leave the possible range
        ax.set_ylim(info.g_min - pad, info.g_max + pad)
    ax.set_xlabel("environment steps (per seed)" if x == "steps" else "episode")
    ax.set_ylabel("episodic return")
    envs = sorted({run.config.env for run in runs})
    ax.set_title(title or " / ".join(envs))
    ax.grid(alpha=0.3)
    spread = "95% t interval of the mean" if band == "ci" else "mean ± 1 std across seeds"
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", frameon=False, title=spread)
    else:  # every seed of every run diverged: say so rather than draw an empty legend
        ax.text(
            0.5,
            0.5,
            "no curve: every seed diverged",
            transform=ax.transAxes,
            ha="center",
            va="center",
            color="#9c1f1f",
        )
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    # The PNG says what it shows (read back by the tests and by any PNG viewer).
    meta = {
        "Title": ax.get_title(),
        "Description": " | ".join(f"{r.config.label} ({len(r.seeds)} seeds)" for r in runs),
        "Software": "rlsweep",
    }
    fig.savefig(tmp, metadata=meta)
    plt.close(fig)
    tmp.replace(out)
    return out


def parallel_coordinates_figure(study, space=None):
    """Optuna's own interactive parallel-coordinates plot of ``study`` (a plotly figure,
    ``optuna.visualization.plot_parallel_coordinate``). Axes: the searched
    hyperparameters and the regret."""
    import optuna.visualization as vis  # a run trains without Optuna
    from optuna.trial import TrialState  # as optuna.visualization

    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        raise ValueError("the study has no complete trial to plot")
    params = [p.name for p in space] if space else None
    fig = vis.plot_parallel_coordinate(study, params=params, target_name="regret")
    fig.update_layout(title=f"{study.study_name}: regret (lower is better)")
    return fig


def parallel_coordinates_html(study, out: str | Path, space=None) -> Path:
    """``parallel_coordinates_figure`` as one HTML file with plotly.js inside it: it opens
    offline, with no CDN."""
    fig = parallel_coordinates_figure(study, space)
    with atomic_path(out, suffix=".html") as tmp:
        fig.write_html(tmp, include_plotlyjs=True, full_html=True)
    return Path(out)


def plot_parallel_coordinates(
    study, out: str | Path, space=None, *, title: str | None = None
) -> Path:
    """One axis per hyperparameter (log axis for log-scaled ones) and one for the objective;
    one line per complete trial, coloured by the objective; the best trial highlighted."""
    import matplotlib  # as plot_runs

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # as plot_runs
    from optuna.trial import TrialState  # as parallel_coordinates_figure

    trials = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
    if not trials:
        raise ValueError("the study has no complete trial to plot")
    names = [p.name for p in space] if space else sorted({k for t in trials for k in t.params})
    specs = {p.name: p for p in (space or [])}
    axes_vals, ticks = [], []
    for name in names:
        vals = [t.params.get(name) for t in trials]
        spec = specs.get(name)
        choices = spec.choices if spec is not None and spec.choices is not None else None
        if choices is None and any(isinstance(v, str) for v in vals):
            choices = tuple(sorted({v for v in vals if v is not None}))
        if choices is not None:
            pos = [
                choices.index(v) / max(len(choices) - 1, 1) if v in choices else np.nan
                for v in vals
            ]
            ticks.append([(i / max(len(choices) - 1, 1), str(c)) for i, c in enumerate(choices)])
        else:
            log = bool(spec.log) if spec is not None else False
            lo = spec.low if spec is not None else min(vals)
            hi = spec.high if spec is not None else max(vals)
            f = np.log10 if log else (lambda x: x)
            span = (f(hi) - f(lo)) or 1.0
            pos = [(f(v) - f(lo)) / span if v is not None else np.nan for v in vals]
            grid = np.linspace(f(lo), f(hi), 4)
            fmt = (lambda g: f"{10**g:.0e}") if log else (lambda g: f"{g:.3g}")
            ticks.append([((g - f(lo)) / span, fmt(g)) for g in grid])
        axes_vals.append(pos)
    obj = np.array([t.value for t in trials], float)
    lo, hi = obj.min(), obj.max()
    span = (hi - lo) or 1.0
    axes_vals.append(list((obj - lo) / span))
    grid = np.linspace(lo, hi, 4)
    ticks.append([((g - lo) / span, f"{g:,.0f}") for g in grid])
    labels = names + ["regret (objective)"]
    data = np.array(axes_vals).T  # [trials, axes]
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(max(7, 1.9 * len(labels)), 4.8), dpi=120)
    cmap = plt.get_cmap("viridis_r")
    order = np.argsort(-obj)  # draw the best last, on top
    for i in order:
        ax.plot(x, data[i], color=cmap((obj[i] - lo) / span), lw=1.0, alpha=0.75)
    best = int(np.argmin(obj))
    ax.plot(
        x,
        data[best],
        color="#d62728",
        lw=3.0,
        label=f"best: trial {trials[best].number} (regret {obj[best]:,.0f})",
    )
    for k, tk in enumerate(ticks):
        ax.axvline(k, color="#333333", lw=0.8)
        for pos, text in tk:
            ax.annotate(
                text,
                (k, pos),
                xytext=(4, 0),
                textcoords="offset points",
                fontsize=7,
                va="center",
                color="#333333",
            )
    ax.set_xticks(x, labels)
    ax.set_yticks([])
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlim(-0.2, len(labels) - 0.6)
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(lo, hi))
    fig.colorbar(sm, ax=ax, pad=0.02, label="regret (lower is better)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), frameon=False)
    ax.set_title(title or f"{study.study_name}: {len(trials)} trials")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(
        tmp,
        metadata={
            "Title": ax.get_title(),
            "Software": "rlsweep",
            "Description": " | ".join(labels),
        },
    )
    plt.close(fig)
    tmp.replace(out)
    return out
