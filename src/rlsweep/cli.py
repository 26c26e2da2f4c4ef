"""Command line: ``rlsweep train | tune | tune-plot | presets | report | study | eval |
compare | runs | plot`` (``rlsweep COMMAND --help``).

Every configuration field is an option (``--batch-size``, ``--lr-policy``...). Precedence:
defaults < ``--config FILE.toml`` < options given on the command line.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from rlsweep.algos.base import ALGORITHMS, algorithm_names, from_dict, get_algorithm
from rlsweep.config import ConfigError, field_type, import_algo_modules, load_toml
from rlsweep.credentials import ENV_VAR, mask, password, redact, resolve_storage
from rlsweep.presets import load_preset, preset_description, preset_names
from rlsweep.tracking import WandbSettings


def _wandb_settings(args: argparse.Namespace):
    """The command's W&B settings, checked (installed, logged in) before any training;
    None without ``--wandb``."""
    if not args.wandb:
        if args.wandb_entity or args.wandb_group:
            raise ConfigError("--wandb-entity and --wandb-group need --wandb PROJECT")
        return None
    settings = WandbSettings(args.wandb, args.wandb_entity, args.wandb_group)
    settings.check()
    return settings


def _warn(message: str) -> None:
    print(f"rlsweep: warning: {message}", file=sys.stderr)


def _opt(name: str) -> str:
    return "--" + name.replace("_", "-")


def _config_fields() -> dict[str, tuple[dataclasses.Field, list[str]]]:
    """Every config field of every algorithm -> (field, algos it belongs to)."""
    out: dict[str, tuple[dataclasses.Field, list[str]]] = {}
    for algo, algorithm in ALGORITHMS.items():
        for f in dataclasses.fields(algorithm.config):
            if f.metadata["kind"] == "meta":  # recorded from other options (--env-module)
                continue
            if f.name in out:
                out[f.name][1].append(algo)
            else:
                out[f.name] = (f, [algo])
    return out


def _flag(text: str) -> bool:
    value = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
    if text.lower() not in value:
        raise argparse.ArgumentTypeError(f"{text!r} is not true or false")
    return value[text.lower()]


def _add_config_options(p: argparse.ArgumentParser, help_algo: str | None = None) -> None:
    common = p.add_argument_group("run")
    hyper = p.add_argument_group("hyperparameters")
    for name, (f, algos) in _config_fields().items():
        if help_algo is not None and help_algo not in algos:
            continue  # the help of one algorithm lists its own options
        group = common if name in ("env", "seeds", "seed", "episodes", "eval_episodes") else hyper
        kind = {"int": int, "float": float, "str": str, "bool": _flag}[field_type(f)]
        only = "" if len(algos) == len(ALGORITHMS) else f" [{'/'.join(algos)}]"
        md = f.metadata
        group.add_argument(
            _opt(name),
            dest=name,
            type=kind,
            default=None,
            choices=md.get("choices"),
            metavar="{true,false}"
            if field_type(f) == "bool"
            else None
            if md.get("choices")
            else name.upper(),
            help=f"{md['help']} ({_defaults_text(name, f, algos)}){only}",
        )


def _defaults_text(name: str, f: dataclasses.Field, algos: list[str]) -> str:
    """``default: 128``, or ``default: 128; ppo: 64`` where an algorithm declares its own."""

    def show(v):
        return str(v).lower() if isinstance(v, bool) else str(v)

    text = f"default: {show(f.default)}"
    for algo in algos[1:]:
        own = {g.name: g.default for g in dataclasses.fields(ALGORITHMS[algo].config)}[name]
        if own != f.default:
            text += f"; {algo}: {show(own)}"
    return text


def _config_from_args(args: argparse.Namespace):
    base: dict[str, Any] = {}
    source = "options"
    if getattr(args, "preset", None):
        base.update(load_preset(args.preset))
        source = f"preset {args.preset!r}"
    if args.config:
        base.update(load_toml(args.config))
        source = f"config file {args.config!r}"
    algo = args.algo or base.get("algo")
    if algo is None:
        names = "|".join(algorithm_names())
        raise ConfigError(f"choose an algorithm with --algo {names} (or give --config)")
    if args.algo and base.get("algo") and args.algo != base["algo"]:
        raise ConfigError(f"--algo {args.algo} contradicts algo={base['algo']!r} in {source}")
    algo_modules = list(base.get("algo_modules", [])) + list(
        getattr(args, "algo_module", None) or []
    )
    import_algo_modules(algo_modules)
    names = get_algorithm(algo).config.field_names()
    given = {}
    for name, (_, algos) in _config_fields().items():
        value = getattr(args, name)
        if value is None:
            continue
        if name not in names:
            raise ConfigError(
                f"{_opt(name)} does not apply to algo {algo!r} (it is a {'/'.join(algos)} option)"
            )
        given[name] = value
    modules = list(base.get("env_modules", [])) + list(getattr(args, "env_module", None) or [])
    if modules:  # recorded in config.toml, so the run folder reruns and evaluates without it
        given["env_modules"] = list(dict.fromkeys(modules))
    return from_dict({**base, "algo": algo, **given}, source=source)


class _StopFlag:
    """First Ctrl-C / SIGTERM: stop at the next chunk boundary. Second: abort now."""

    def __init__(self) -> None:
        self.requested = False

    def install(self) -> None:
        def handler(signum, frame):
            if self.requested:
                raise KeyboardInterrupt
            self.requested = True
            print(
                "\nrlsweep: stopping after the current chunk (press Ctrl-C again to abort)",
                file=sys.stderr,
            )

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def __call__(self) -> bool:
        return self.requested


def cmd_train(args: argparse.Namespace) -> int:
    stop = _StopFlag()  # first: a signal during the imports below stops at chunk one
    stop.install()
    from rlsweep.experiment import (  # loads JAX/SciPy/Optuna: not at --help
        default_run_name,
        efficiency_line,
        run_experiment,
    )

    cfg = _config_from_args(args)
    _describe_task(args, cfg.env)
    if args.max_steps is None and not (args.preset or args.config):
        _max_steps_notice(cfg)
    wandb = _wandb_settings(args)
    out = Path(args.out) if args.out else Path("runs") / default_run_name(cfg)
    result = run_experiment(
        cfg,
        out,
        overwrite=args.overwrite,
        fresh=args.fresh,
        checkpoint_every=args.checkpoint_every,
        progress=not args.quiet,
        tensorboard=args.tensorboard,
        should_stop=stop,
        wandb=wandb,
    )
    s = result.summary
    n = s["last_n"]
    status = "finished" if result.complete else "STOPPED before the end (partial results)"
    print(f"{cfg.label}: {status}; run folder {out}")
    if s.get(f"mean_return_last{n}") is not None:
        print(
            f"  mean return, last {n} episodes: {s[f'mean_return_last{n}']:.2f} "
            f"± {s[f'std_return_last{n}']:.2f} (std across {len(result.seeds)} seeds)"
        )
    if s.get("mean_regret") is not None:
        print(f"  regret: {s['mean_regret']:.0f} ± {s['std_regret']:.0f}")
    if s.get("eval"):
        e = s["eval"]
        where = "Gymnasium" if e.get("env", "gymnasium.make") == "gymnasium.make" else "its JAX env"
        print(
            f"  greedy evaluation in {where} ({e['episodes_per_seed']} episodes x seed): "
            f"{e['mean_return']:.2f} ± {e['std_return']:.2f}"
        )
    if s.get("diverged_seeds"):
        print(f"  diverged seeds (left out of the statistics): {s['diverged_seeds']}")
    if s.get("env_steps_per_s"):
        print(
            f"  {s['env_steps']:,} env steps in {s['train_time_s']:.1f} s "
            f"({s['env_steps_per_s']:,.0f} steps/s; compile {s['compile_time_s']:.1f} s)"
        )
    if line := efficiency_line(s):
        print(f"  {line}")
    return 0 if result.complete else 130


def _max_steps_notice(cfg) -> None:
    """Say so where the default ``--max-steps`` (the seed study's 500) cuts the task's
    own, longer episodes (MinAtar's and MuJoCo's 1,000 steps)."""
    from rlsweep.envs.gym_host import env_facts  # builds the environment (cached)

    try:
        limit = getattr(env_facts(cfg.env), "time_limit", None)
    except ConfigError:  # an environment that cannot be trained: the run says why
        return
    if limit is not None and limit > cfg.max_steps:
        _warn(
            f"episodes end at --max-steps {cfg.max_steps} (the default), before "
            f"{cfg.env}'s own limit of {limit:,} steps; --max-steps {limit} runs them to it"
        )


def cmd_tune(args: argparse.Namespace) -> int:
    stop = _StopFlag()  # first: a signal during the imports below stops at chunk one
    stop.install()
    from rlsweep import tune  # loads JAX/SciPy/Optuna: not at --help

    cfg = _config_from_args(args)
    _check_heartbeat(args)
    if args.seed is None:  # tuning seeds are kept apart from the report's seeds 0, 1, ...
        cfg = cfg.replace(seed=tune.TUNING_SEED_BASE)
    overrides = tune.load_toml_tables(args.space) if args.space else {}
    fixed = {k: v for k, v in overrides.items() if not isinstance(v, dict)}
    if fixed:
        cfg = cfg.replace(**fixed)
    space = tune.search_space(cfg, overrides)
    name = args.study or tune.default_study_name(cfg)
    out = Path(args.out) if args.out else Path("tunes") / name.replace("/", "_")
    out.mkdir(parents=True, exist_ok=True)
    storage = resolve_storage(args.storage, args.storage_file, warn=_warn) or (
        f"sqlite:///{(out / 'study.db').resolve()}"
    )
    wandb = _wandb_settings(args)
    from rlsweep.workers import storage_errors  # loads Optuna: not at --help

    with storage_errors(storage):
        return _tune(args, tune, cfg, name, out, storage, space, stop, wandb)


def _tune(args, tune, cfg, name, out, storage, space, stop, wandb) -> int:
    if args.batch is None:
        from rlsweep.tune import default_batch  # loads JAX/SciPy/Optuna: not at --help

        args.batch = default_batch(cfg.algo, cfg.episodes)
    study = tune.run_study(
        cfg,
        trials=args.trials,
        batch=args.batch,
        storage=storage,
        study_name=name,
        space=space,
        sampler_seed=args.sampler_seed,
        progress=not args.quiet,
        should_stop=stop,
        log=(lambda s: None) if args.quiet else print,
        heartbeat=args.heartbeat,
        checkpoint_dir=out / "checkpoints",
        checkpoint_every=args.checkpoint_every,
        fresh=args.fresh,
        wandb=wandb,
        pruner=args.pruner,
    )
    from optuna.trial import TrialState  # Optuna loads with the sweep, not at `rlsweep --help`

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        print("rlsweep: no complete trial yet", file=sys.stderr)
        return 130 if stop() else 1
    best = tune.best_config(study, cfg)
    pruned = sum(
        t.state == TrialState.PRUNED and not t.user_attrs.get("surplus")
        for t in study.get_trials(deepcopy=False)
    )
    note = (
        f"best of {len(complete)} complete trials"
        + (f" ({pruned} pruned)" if pruned else "")
        + f" of study {name!r}: regret "
        f"{study.best_value:,.1f} (trial {study.best_trial.number})"
    )
    tune.export_preset(best, out / "best.toml", note)
    if args.export_best:
        tune.export_preset(best, args.export_best, note)
    print(note)
    for k, v in study.best_trial.params.items():
        print(f"  {k} = {v}")
    print(f"study: {mask(storage)} (name {name!r}); best configuration: {out / 'best.toml'}")
    from rlsweep.analysis.plots import (  # loads JAX/SciPy/Optuna: not at --help
        parallel_coordinates_html,
        plot_parallel_coordinates,
    )

    figures = [
        plot_parallel_coordinates(study, out / "parallel_coordinates.png", space),
        parallel_coordinates_html(study, out / "parallel_coordinates.html", space),
    ]
    print(f"parallel coordinates: {figures[0]} and {figures[1]} (interactive, offline)")
    return 130 if stop() and len(complete) + pruned < args.trials else 0


def cmd_tune_plot(args: argparse.Namespace) -> int:
    import optuna  # as _tune

    from rlsweep import tune  # loads JAX/SciPy/Optuna: not at --help
    from rlsweep.analysis.plots import (
        plot_parallel_coordinates,  # loads JAX/SciPy/Optuna: not at --help
    )

    target = args.study or resolve_storage(None, args.storage_file)
    if target is None:
        raise ConfigError(
            f"give a tune folder or a storage URL (or --storage-file FILE, or ${ENV_VAR})"
        )
    if args.study and "://" in args.study and password(args.study) is not None:
        _warn(
            "a password on the command line is visible to every user of this machine (ps); "
            f"put the URL in ${ENV_VAR} or a file for --storage-file instead"
        )
    if "://" in target:
        storage, folder = target, Path(".")
    else:
        folder = Path(target)
        if not (folder / "study.db").is_file():
            raise ConfigError(
                f"{target!r} is neither a storage URL nor a tune folder with study.db"
            )
        storage = f"sqlite:///{(folder / 'study.db').resolve()}"
    try:
        names = optuna.get_all_study_names(storage)
    except Exception as e:  # sqlalchemy errors: unreachable server, bad URL
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConfigError(
            f"cannot open study storage {mask(storage)!r}: {redact(msg, storage)}"
        ) from None
    name = args.study_name or (names[0] if len(names) == 1 else None)
    if name is None or name not in names:
        raise ConfigError(f"choose a study with --study-name; the storage holds: {names}")
    study = optuna.load_study(study_name=name, storage=storage)
    space = tune.study_space(study)
    out = Path(args.out) if args.out else folder / "parallel_coordinates.png"
    try:
        plot_parallel_coordinates(study, out, space)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    print(f"wrote {out}")
    return 0


def cmd_presets(args: argparse.Namespace) -> int:
    for name in preset_names():
        values = load_preset(name)
        print(f"{name}")
        print(f"    {preset_description(name)}")
        print("    " + ", ".join(f"{k}={v}" for k, v in values.items()))
    return 0


def _check_budget(args: argparse.Namespace) -> None:
    for name in ("episodes", "seeds"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ConfigError(f"--{name} {v} is out of range; must be >= 1")


def _quick_note(quick: dict) -> str:
    """The page's note on the quick budget (its episodes and seeds are on the page's own
    line, as the runs had them)."""
    return f"quick: networks capped at {quick['hidden_cap']} units"


def _only(experiments: list, only: list[str] | None) -> list:
    """The grid's experiments that ``--only`` names (all without it); a name outside the
    grid is refused."""
    if not only:
        return experiments
    names = [ex.name for ex in experiments]
    unknown = [n for n in only if n not in names]
    if unknown:
        raise ConfigError(
            f"--only: {unknown[0]!r} is not in the grid; choose from: {', '.join(names)}"
        )
    return [ex for ex in experiments if ex.name in only]


def cmd_report(args: argparse.Namespace) -> int:
    stop = _StopFlag()  # first: a signal during the imports below stops at chunk one
    stop.install()
    from rlsweep.seedreport.report import (  # loads JAX/SciPy/Optuna: not at --help
        QUICK,
        report_experiments,
        run_report,
    )

    _check_budget(args)
    for d in args.with_sweeps or []:
        if not (Path(d) / "study.db").is_file():
            raise ConfigError(f"--with-sweeps: {d!r} is not a tune folder (no study.db)")
    design, seeds = None, args.seeds
    if args.until_decided:
        design = _design(args)
        if seeds is not None and seeds != design.looks[0]:
            raise ConfigError(
                f"--seeds {seeds} with --until-decided: the runs start at the first look's "
                f"seeds ({design.looks[0]}); give --looks {seeds} ... instead"
            )
        seeds = design.looks[0]
    elif args.looks or args.max_seeds or args.budget is not None:
        raise ConfigError("--looks, --max-seeds and --budget go with --until-decided")
    experiments = report_experiments(
        args.envs,
        args.episodes,
        seeds,
        args.quick,
        args.eval_episodes,
        args.precision,
        controls=args.controls,
    )
    experiments = _only(experiments, args.only)
    shared = _shared(args)
    wandb = _wandb_settings(args)
    out = Path(args.out or ("reports/quick" if args.quick else "reports/seed"))
    note = _quick_note(QUICK) if args.quick else ""
    page = run_report(
        out,
        experiments,
        band=args.band,
        progress=not args.quiet,
        should_stop=stop,
        title_note=note,
        sweeps=args.with_sweeps,
        checkpoint_every=args.checkpoint_every,
        fresh=args.fresh,
        wandb=wandb,
        design=design,
        budget=args.budget,
        shared=shared,
    )
    if page is None:
        print(
            f"rlsweep: report stopped; finished runs are kept in {out / 'runs'}; rerun the "
            "same command to resume",
            file=sys.stderr,
        )
        return 130
    print(
        f"wrote {page}" if shared is None or shared.last else f"done; another worker writes {page}"
    )
    return 0


def _shared(args: argparse.Namespace):
    """``report --storage``: the programs shared through that storage (None: this worker
    trains the grid alone; ``$RLSWEEP_STORAGE`` is tune's and study's default, not
    report's)."""
    _check_heartbeat(args)
    if not (args.storage or args.storage_file):
        return None
    from rlsweep.workers import Shared  # loads Optuna: not at --help

    return Shared(resolve_storage(args.storage, args.storage_file, warn=_warn), args.heartbeat)


def _given(value, default):
    return default if value is None else value


def cmd_study(args: argparse.Namespace) -> int:
    stop = _StopFlag()  # first: a signal during the imports below stops at chunk one
    stop.install()
    from rlsweep.seedreport import study  # loads JAX/SciPy/Optuna: not at --help
    from rlsweep.seedreport.report import (  # loads JAX/SciPy/Optuna: not at --help
        QUICK,
        report_experiments,
    )

    _check_budget(args)
    defaults = study.QUICK_STUDY if args.quick else study.FULL_STUDY
    experiments = report_experiments(
        args.envs, args.episodes, args.seeds, args.quick, None, args.precision
    )
    experiments = _only(experiments, args.only)
    out = Path(args.out or ("reports/study-quick" if args.quick else "reports/study"))
    storage = resolve_storage(args.storage, args.storage_file, warn=_warn)
    note = _quick_note(QUICK) + "; sweeps keep the presets' shapes" if args.quick else ""
    from rlsweep.workers import Shared, storage_errors  # as tune

    # a storage given: the finals' programs are shared by the study's workers too
    shared = Shared(storage) if storage else None
    with storage_errors(storage or "sqlite"):
        page = study.run(
            out,
            experiments,
            trials=_given(args.trials, defaults["trials"]),
            tune_seeds=_given(args.tune_seeds, defaults["tune_seeds"]),
            tune_episodes=_given(args.tune_episodes, defaults.get("tune_episodes")),
            hidden_cap=QUICK["hidden_cap"] if args.quick else None,
            fixed_shape=args.quick,
            batch=args.batch,
            pruner=args.pruner,
            storage=storage,
            sampler_seed=args.sampler_seed,
            sweeps_only=args.sweeps_only,
            estimate_cost=not args.no_estimate,
            band=args.band,
            progress=not args.quiet,
            should_stop=stop,
            log=print,
            checkpoint_every=args.checkpoint_every,
            fresh=args.fresh,
            note=note,
            suffix="-quick" if args.quick else "",
            prefix=args.study_prefix,
            shared=shared,
        )
    if page is None:
        print(
            f"rlsweep: study stopped; finished trials and runs are kept in {out}; rerun the "
            "same command to resume",
            file=sys.stderr,
        )
        return 130
    if args.sweeps_only or shared is None or shared.last:
        print(f"wrote {page}")
    else:
        print(f"done; another worker writes {page}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from rlsweep.evaluate import (  # loads JAX/SciPy/Optuna: not at --help
        check_video_path,
        evaluate_run,
        record_video,
    )
    from rlsweep.experiment import load_run  # loads JAX/SciPy/Optuna: not at --help

    if args.episodes < 0:
        raise ConfigError(f"--episodes {args.episodes} is out of range; must be >= 0")
    if args.video:
        check_video_path(args.video)  # before any work
    run = load_run(args.run)
    if args.episodes > 0:
        returns = evaluate_run(
            run, seed=args.seed, episodes=args.episodes, max_steps=args.max_steps
        )
        rows = np.atleast_2d(returns)
        seeds = run.seeds if args.seed is None else [args.seed]
        from rlsweep.envs.gym_eval import has_gymnasium_twin

        env = run.config.env
        where = f"gymnasium.make({env!r})" if has_gymnasium_twin(env) else f"its JAX env {env!r}"
        print(
            f"{run.config.label}: greedy return over {args.episodes} episodes per seed in {where}"
        )
        for s, r in zip(seeds, rows):
            print(f"  seed {s}: {r.mean():.2f} ± {r.std():.2f}")
        if len(seeds) > 1:
            print(f"  all seeds: {rows.mean():.2f} ± {rows.std():.2f}")
    if args.video:
        seed = run.seeds[0] if args.seed is None else args.seed
        frames = record_video(run, seed, args.video, max_steps=args.max_steps)
        print(f"wrote {args.video} ({frames} frames: seed {seed}'s first evaluation episode)")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from rlsweep.analysis.plots import plot_runs  # loads JAX/SciPy/Optuna: not at --help
    from rlsweep.experiment import load_run  # loads JAX/SciPy/Optuna: not at --help

    runs = [load_run(p) for p in args.runs]
    for env_id in {r.config.env for r in runs}:
        _describe_task(args, env_id)
    out = Path(args.out)
    plot_runs(runs, out, title=args.title, smooth=args.smooth, x=args.x)
    print(f"wrote {out}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:

    from rlsweep.analysis.compare import (  # loads JAX/SciPy/Optuna: not at --help
        compare_runs,
        format_comparison,
    )
    from rlsweep.run_folder import is_finished_run, load_run  # no JAX: compare starts fast

    for p in args.runs:
        if not is_finished_run(p):
            raise ConfigError(f"{p!r} is not a finished run folder (no complete summary.json)")
    if args.names and len(args.names) != len(args.runs):
        raise ConfigError(
            f"--names: give one name per run ({len(args.runs)}), not {len(args.names)}"
        )
    if args.equivalence is not None and not 0 < args.equivalence < 1:
        raise ConfigError(f"--equivalence {args.equivalence}: give a fraction in (0, 1)")
    runs = [load_run(p, params=False) for p in args.runs]  # the tests need no parameters
    _describe_task(args, runs[0].config.env)  # compare_runs refuses runs of two tasks
    if args.until_decided:
        return _compare_until_decided(args)
    data = compare_runs(runs, args.names, args.equivalence)
    print(json.dumps(data, indent=2, default=float) if args.json else format_comparison(data))
    return 0


def _looks(args: argparse.Namespace) -> tuple[int, ...]:
    """The design's looks: ``--looks``, else the default ones cut at ``--max-seeds``."""
    from rlsweep.analysis.sequential import DEFAULT_LOOKS, looks_problem

    if args.looks:
        looks = tuple(args.looks)
    else:
        top = args.max_seeds or DEFAULT_LOOKS[-1]
        looks = tuple(n for n in DEFAULT_LOOKS if n < top) + (top,)
    if args.max_seeds and looks[-1] > args.max_seeds:
        raise ConfigError(f"--looks {looks}: the last look is above --max-seeds {args.max_seeds}")
    problem = looks_problem(looks)
    if problem:
        raise ConfigError(f"--looks {' '.join(map(str, looks))}: {problem}")
    return looks


def _design(args: argparse.Namespace):
    """The group-sequential design ``--until-decided`` runs (``--looks``, ``--max-seeds``),
    its ``--budget`` checked."""
    from rlsweep.analysis.sequential import Design

    if args.budget is not None and args.budget <= 0:
        raise ConfigError(f"--budget {args.budget:g}: give a positive number of seconds")
    return Design(_looks(args))


def _compare_until_decided(args: argparse.Namespace) -> int:
    stop = _StopFlag()
    stop.install()
    from rlsweep.analysis.until_decided import compare_until_decided, format_until_decided
    from rlsweep.experiment import run_experiment  # loads JAX: only where it trains

    def train(items) -> bool:
        return all(
            run_experiment(cfg, out, progress=not args.quiet, should_stop=stop).complete
            for cfg, out in items
        )

    design = _design(args)
    log = (lambda line: None) if args.json else (lambda line: print(line, flush=True))
    record = compare_until_decided(
        args.runs, args.names, design, train, log=log, budget=args.budget
    )
    print(json.dumps(record, indent=2, default=float) if args.json else
          "\n" + format_until_decided(record))  # fmt: skip
    return 0


def cmd_runs(args: argparse.Namespace) -> int:

    from rlsweep.analysis.runs import (  # loads JAX/SciPy/Optuna: not at --help
        COLUMNS,
        format_table,
        runs_table,
    )

    rows = runs_table(args.dirs, sort=args.sort)
    if args.json:
        print(json.dumps(rows, indent=2, default=_json_number))
    elif args.csv:
        w = csv.DictWriter(sys.stdout, fieldnames=list(COLUMNS), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    elif rows:
        print(format_table(rows))
    else:
        print(f"no finished run under {', '.join(args.dirs)}", file=sys.stderr)
    return 0


def _json_number(v):
    return float(v)


def _add_trial_options(p: argparse.ArgumentParser) -> None:
    """--batch and --pruner, as tune and study share them."""
    p.add_argument(
        "--batch",
        type=int,
        help="trials asked and trained at once (default on a CPU: dqn 4 from 50 episodes "
        "a trial, else 1, as measured by benchmarks/tune.py; 16 on an accelerator)",
    )
    p.add_argument(
        "--pruner",
        choices=("none", "median", "hyperband"),
        default="none",
        help="stop bad trials early (default none): each trial reports its regret, projected "
        "to the whole budget, 10 times over its budget; median stops one worse than the complete trials' median "
        "at the same episode, hyperband runs Hyperband over the episode budget",
    )


def build_parser(help_algo: str | None = None) -> argparse.ArgumentParser:
    """The command line, one function per subcommand. ``help_algo``: list only that
    algorithm's configuration options (``rlsweep train --algo ppo --help``); parsing
    always knows every algorithm's, so that one given to another algorithm gets its own
    one-line error."""
    p = argparse.ArgumentParser(
        prog="rlsweep",
        description=(
            "Train, compare and tune RL agents on many seeds at once (one compiled JAX "
            "program per population)."
        ),
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _train_parser(sub, help_algo)
    _tune_parser(sub, help_algo)
    _tune_plot_parser(sub)
    _presets_parser(sub)
    _report_parser(sub)
    _study_parser(sub)
    _eval_parser(sub)
    _compare_parser(sub)
    _runs_parser(sub)
    _plot_parser(sub)
    return p


def _add_env_module_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--env-module",
        action="append",
        metavar="MODULE",
        help="import MODULE first, to register its Gymnasium environments (repeatable)",
    )


def _add_wandb_options(parser: argparse.ArgumentParser, per_trial: bool) -> None:
    w = parser.add_argument_group("Weights & Biases (pip install 'rlsweep[wandb]')")
    w.add_argument(
        "--wandb",
        metavar="PROJECT",
        help="also log to this W&B project: one W&B run per seed"
        + (" per trial" if per_trial else "")
        + " (WANDB_MODE=offline: no account or network; `wandb sync` later)",
    )
    w.add_argument("--wandb-entity", metavar="ENTITY", help="W&B entity (team or user)")
    w.add_argument(
        "--wandb-group",
        metavar="GROUP",
        help="W&B group (default: the rlsweep run's folder name; tune: the study)",
    )


def _add_algo_module_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--algo-module",
        action="append",
        metavar="MODULE",
        help="import MODULE first, to register its algorithms (repeatable; "
        "docs/adding-an-algorithm.md)",
    )


def _add_task_options(p: argparse.ArgumentParser) -> None:
    """``--threshold`` and ``--return-range``: what rlsweep cannot know of a task."""
    p.add_argument(
        "--threshold",
        type=float,
        metavar="RETURN",
        help="the task's 'solved' return of the 100-episode moving average, for the "
        "episodes to threshold (known for CartPole-v1, Acrobot-v1, MountainCar-v0; "
        "Gymnasium's reward_threshold elsewhere, where it has one)",
    )
    p.add_argument(
        "--return-range",
        type=float,
        nargs=2,
        metavar=("WORST", "BEST"),
        help="the worst and best return of an episode: BEST is regret's G_max, the range "
        "normalises the spread (known for CartPole-v1 and Acrobot-v1)",
    )


def _describe_task(args: argparse.Namespace, env_id: str) -> None:
    from rlsweep.envs import describe_task

    describe_task(env_id, threshold=args.threshold, return_range=args.return_range)


def _train_parser(sub, help_algo: str | None = None) -> None:
    """``rlsweep train``: one configuration on N seeds."""
    t = sub.add_parser(
        "train",
        help="train one configuration on N seeds",
        description="Train one agent variant on N seeds at once and write a "
        "run folder (config, per-episode CSV, summary, "
        "parameters, curve).",
    )
    t.add_argument("--algo", choices=algorithm_names(), help=_algo_help())
    t.add_argument(
        "--preset",
        metavar="NAME",
        help="start from a preset (rlsweep presets lists them); options given here override it",
    )
    t.add_argument(
        "--config",
        metavar="FILE.toml",
        help="configuration file (keys as the "
        "options, e.g. lr = 0.003); options given here override it",
    )
    t.add_argument(
        "--out", metavar="DIR", help="run folder (default runs/<env>_<variant>_<config hash>)"
    )
    t.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    _add_checkpoint_options(t)
    _add_distributed_options(t)
    t.add_argument("--tensorboard", metavar="DIR", help="also write TensorBoard event files")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_task_options(t)
    _add_config_options(t, help_algo)
    t.set_defaults(func=cmd_train)
    _add_env_module_option(t)
    _add_wandb_options(t, per_trial=False)
    _add_algo_module_option(t)


def _tune_parser(sub, help_algo: str | None = None) -> None:
    """``rlsweep tune``: an Optuna study over the algorithm's search space."""
    tn = sub.add_parser(
        "tune",
        help="tune hyperparameters with Optuna (regret objective, batched trials)",
        description="Run, resume or join an Optuna study over the algorithm's search space "
        "(TPE, seeded). The objective is the regret averaged over seeds. --batch K trains K "
        "trials at a time, grouped by shape into one compiled program each.",
    )
    tn.add_argument("--algo", choices=algorithm_names(), help=_algo_help())
    tn.add_argument("--preset", metavar="NAME", help="base configuration from a preset")
    tn.add_argument("--config", metavar="FILE.toml", help="base configuration file")
    tn.add_argument(
        "--trials",
        type=int,
        default=32,
        help="complete trials the study should hold (default 32); workers stop when it does",
    )
    tn.add_argument(
        "--storage",
        help="Optuna storage URL (default: $RLSWEEP_STORAGE, else a sqlite file OUT/study.db; "
        "postgresql://user:pw@host/db lets many workers join; a password is better kept "
        "in $RLSWEEP_STORAGE or --storage-file, out of ps)",
    )
    tn.add_argument(
        "--storage-file",
        metavar="FILE",
        help="read the storage URL from FILE's first line (keeps a password out of ps)",
    )
    tn.add_argument("--study", help="study name (default <algo>-<variant>-<env>)")
    tn.add_argument("--out", metavar="DIR", help="output folder (default tunes/<study>)")
    tn.add_argument(
        "--space",
        metavar="FILE.toml",
        help="search-space overrides: name = {low, high, log} | {choices = [...]} | a fixed value",
    )
    tn.add_argument(
        "--checkpoint-every",
        type=_checkpoint_every,
        default=60.0,
        metavar="SECONDS",
        help="save running trials this often, in OUT/checkpoints (default 60; 0: never); the "
        "retry of a killed or stopped trial resumes from its checkpoint exactly",
    )
    tn.add_argument(
        "--fresh", action="store_true", help="discard the trial checkpoints found in OUT"
    )
    tn.add_argument("--sampler-seed", type=int, default=0, help="TPE sampler seed")
    _add_trial_options(tn)
    _add_heartbeat_option(
        tn,
        "heartbeat period of running trials (default 10 s); a trial silent for 3 periods "
        "(its worker died) is failed and retried once by whichever worker sees it",
    )
    tn.add_argument(
        "--export-best",
        metavar="FILE.toml",
        help="write the best configuration as a preset for `train --config` / `report`",
    )
    tn.add_argument("--quiet", action="store_true")
    _add_config_options(tn, help_algo)
    _add_devices_option(tn)
    tn.set_defaults(func=cmd_tune)
    _add_env_module_option(tn)
    _add_wandb_options(tn, per_trial=True)
    _add_algo_module_option(tn)


def _tune_plot_parser(sub) -> None:
    """``rlsweep tune-plot``: a study's parallel coordinates."""
    tp = sub.add_parser("tune-plot", help="parallel-coordinates plot of a study")
    tp.add_argument(
        "study",
        metavar="STUDY",
        nargs="?",
        help="a tune output folder, or a storage URL (default: --storage-file, or "
        "$RLSWEEP_STORAGE)",
    )
    tp.add_argument("--storage-file", metavar="FILE", help="read the storage URL from FILE")
    tp.add_argument("--study-name", help="which study, if the storage holds several")
    tp.add_argument("--out", help="PNG file (default STUDY/parallel_coordinates.png)")
    tp.set_defaults(func=cmd_tune_plot)


def _presets_parser(sub) -> None:
    """``rlsweep presets``."""
    pr = sub.add_parser("presets", help="list the shipped presets with their values")
    pr.set_defaults(func=cmd_presets)


def _report_parser(sub) -> None:
    """``rlsweep report``: the seed study's grid and its page."""
    rp = sub.add_parser(
        "report",
        help="rerun the seed report's grid and write an HTML report",
        description="Train the eight presets (DQN mean/max, REINFORCE with and without the "
        "TD(0) baseline, on CartPole-v1 and Acrobot-v1), reusing finished runs, and write "
        "OUT/index.html with the figures as PNG.",
    )
    rp.add_argument(
        "--out",
        metavar="DIR",
        help="report folder (default reports/seed, or reports/quick with --quick)",
    )
    rp.add_argument("--episodes", type=int, help="episodes per run (default: the presets' 500)")
    rp.add_argument("--seeds", type=int, help="seeds per run (default 5)")
    rp.add_argument("--eval-episodes", type=int, help="Gymnasium evaluation episodes per seed")
    rp.add_argument("--envs", nargs="+", metavar="ENV", help="subset of CartPole-v1 Acrobot-v1")
    rp.add_argument(
        "--quick",
        action="store_true",
        help="a first look in a few minutes: 100 episodes, 3 seeds, networks capped at 64 units",
    )
    rp.add_argument(
        "--band",
        choices=("std", "ci"),
        default="std",
        help="curve band: +/- 1 std (default) or 95%% t interval of the mean",
    )
    rp.add_argument(
        "--precision",
        choices=("fp32", "bf16"),
        default="fp32",
        help="matrix products of every run: fp32 (default) or bf16 (bfloat16 inputs, "
        "float32 accumulation); the page says which",
    )
    rp.add_argument(
        "--controls",
        action="store_true",
        help="also train each DQN aggregation with the other's tuned hyperparameters (4 "
        "more runs, in the presets' compiled programs), so that the aggregation's effect is "
        "tested at fixed hyperparameters as well as between the tuned presets",
    )
    rp.add_argument(
        "--only",
        nargs="+",
        metavar="NAME",
        help="train and check only these runs of the grid (preset names, e.g. "
        "cartpole-reinforce cartpole-reinforce-td0); the claims about other runs are left out",
    )
    _add_sequential_options(rp, "claim row of the seed's conclusions")
    rp.add_argument(
        "--storage",
        metavar="URL",
        help="share the grid's programs with every worker given the same URL, grid and --out "
        "(an Optuna storage: postgresql://user@host/db for many machines, whose workers "
        "must share the --out folder); each program trains once, a dead worker's is resumed "
        "by another from its checkpoint, and the worker that finishes the last writes the page",
    )
    rp.add_argument("--storage-file", metavar="FILE", help="read the --storage URL from FILE")
    _add_heartbeat_option(
        rp,
        "with --storage: a running program's heartbeat period (default 10 s); a program "
        "silent for 3 periods (its worker died) is taken again by another worker",
    )
    rp.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_checkpoint_options(rp)
    rp.add_argument(
        "--with-sweeps",
        nargs="+",
        metavar="TUNE_DIR",
        help="add the parallel-coordinates plots and best configurations of these tune folders",
    )
    rp.set_defaults(func=cmd_report)
    _add_wandb_options(rp, per_trial=False)
    _add_algo_module_option(rp)


def _study_parser(sub) -> None:
    """``rlsweep study``: the seed study's whole procedure."""
    st = sub.add_parser(
        "study",
        help="the seed report's whole study: 8 sweeps, their picks trained, one HTML report",
        description="Sweep each of the report's 8 experiments with Optuna (regret objective, "
        "tuning seeds 10000.., TPE seeded), train each sweep's best configuration beside the "
        "seed's preset on the report's seeds, and write OUT/index.html: figures 1-4 for both, "
        "figures 5-12 (parallel coordinates, PNG and interactive), the picks against the "
        "seed's, and the seed's conclusions checked for both. Prints the cost first; reruns "
        "resume.",
    )
    st.add_argument(
        "--out", metavar="DIR", help="study folder (default reports/study, or reports/study-quick)"
    )
    st.add_argument("--trials", type=int, help="finished trials per sweep (default 16; --quick: 4)")
    st.add_argument("--tune-seeds", type=int, help="seeds per trial (default 3; --quick: 2)")
    st.add_argument(
        "--tune-episodes",
        type=int,
        help="episodes per trial (default: the report's budget; --quick: 50)",
    )
    _add_trial_options(st)
    st.add_argument("--sampler-seed", type=int, default=0, help="TPE sampler seed")
    st.add_argument(
        "--storage",
        help="Optuna storage URL shared by the 8 sweeps (default: $RLSWEEP_STORAGE, else "
        "OUT/sweeps/study.db); postgresql://... lets workers on many machines share them",
    )
    st.add_argument("--storage-file", metavar="FILE", help="read the storage URL from FILE")
    st.add_argument(
        "--study-prefix",
        metavar="NAME",
        help="prefix of the 8 Optuna studies' names (<prefix>-<preset>), for a storage that "
        "holds several studies",
    )
    st.add_argument(
        "--sweeps-only",
        action="store_true",
        help="stop after the sweeps (a helper worker: the workers without it train the finals, "
        "sharing their programs where a --storage is given)",
    )
    st.add_argument(
        "--no-estimate", action="store_true", help="skip the cost estimate (and its probes)"
    )
    st.add_argument("--episodes", type=int, help="episodes of the final runs (default 500)")
    st.add_argument("--seeds", type=int, help="seeds of the final runs (default 5)")
    st.add_argument("--envs", nargs="+", metavar="ENV", help="subset of CartPole-v1 Acrobot-v1")
    st.add_argument(
        "--only", nargs="+", metavar="NAME", help="a subset of the grid's experiments (presets)"
    )
    st.add_argument(
        "--quick",
        action="store_true",
        help="the same study on tiny budgets: 4 trials of 2 seeds x 50 episodes per sweep, "
        "network shapes kept at the presets' (one compiled program per sweep), finals as "
        "report --quick",
    )
    st.add_argument("--band", choices=("std", "ci"), default="std", help="curve band")
    st.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_checkpoint_options(st)
    st.set_defaults(func=cmd_study)


def _eval_parser(sub) -> None:
    """``rlsweep eval``: a run's greedy policies in Gymnasium (or the run's JAX env)."""
    ev = sub.add_parser(
        "eval",
        help="evaluate a run's greedy policies in Gymnasium; record a video",
        description="Replay each seed's greedy policy in gymnasium.make(env), or in the run's "
        "JAX environment where Gymnasium has no such task (the evaluation "
        "seeds of training's own evaluation) and print the returns; --video renders one "
        "episode to a GIF, or an MP4 with pip install 'rlsweep[video]'.",
    )
    ev.add_argument("run", metavar="RUN", help="run folder")
    ev.add_argument("--seed", type=int, help="one seed of the run (default: all; video: first)")
    ev.add_argument(
        "--episodes", type=int, default=20, help="episodes per seed (default 20; 0: none)"
    )
    ev.add_argument("--max-steps", type=int, help="cut episodes at this many steps")
    ev.add_argument("--video", metavar="OUT.gif|OUT.mp4", help="record one greedy episode")
    ev.set_defaults(func=cmd_eval)
    _add_env_module_option(ev)
    _add_algo_module_option(ev)


def _compare_parser(sub) -> None:
    """``rlsweep compare``: finished runs of one task, every pair tested."""
    cp = sub.add_parser(
        "compare",
        help="compare finished runs of one task: metrics and a test for every pair",
        description="Per run: final performance, regret, episodes to the threshold and "
        "stability over its seeds; for every pair, the estimate with a 95% interval, the "
        "p-value of an exact permutation test and a plain reading (docs/statistics.md).",
    )
    cp.add_argument("runs", nargs="+", help="run folders (at least two, one task)")
    cp.add_argument("--names", nargs="+", help="names to print instead of the folder names")
    cp.add_argument("--json", action="store_true", help="print JSON instead of a table")
    cp.add_argument(
        "--equivalence",
        type=float,
        metavar="FRACTION",
        help="also test equivalence (TOST) of final performance and regret for every pair, "
        "margin FRACTION of the first run's mean (0.1: they differ by less than 10%%)",
    )
    _add_sequential_options(cp, "pair's final-performance and regret comparison")
    cp.add_argument("--quiet", action="store_true", help="no progress bars while training")
    _add_task_options(cp)
    _add_devices_option(cp)
    cp.set_defaults(func=cmd_compare)


def _add_sequential_options(parser, claims: str) -> None:
    """``--until-decided`` and its design's options (compare and report)."""
    parser.add_argument(
        "--until-decided",
        action="store_true",
        help=f"train more seeds of the runs' configurations, look by look, until every {claims} "
        "is decided or stopped, with a 5%% error rate over all looks and claims "
        "(docs/statistics.md, 'Seeds until decided')",
    )
    parser.add_argument("--looks", type=int, nargs="+", metavar="N",
                        help="seeds per run at each look (default 5 10 15 20 25)")  # fmt: skip
    parser.add_argument("--max-seeds", type=int, metavar="N",
                        help="the last look (the default looks cut at N)")  # fmt: skip
    parser.add_argument("--budget", type=float, metavar="SECONDS",
                        help="do not start a look whose training would end past SECONDS from "
                        "now (estimated from the runs' own seconds per seed); its claims stay "
                        "open")  # fmt: skip


def _runs_parser(sub) -> None:
    """``rlsweep runs``: the finished runs under folders."""
    rn = sub.add_parser(
        "runs",
        help="list the finished runs under folders: one row each",
        description="Every finished run at or under DIR (run, report and tune folders, at "
        "any depth): id, algorithm, variant, environment, seeds (diverged), episodes, "
        "last-100 mean, IQM, regret, steps/s, date. rlsweep.load_runs(DIR) gives every "
        "episode as a pandas DataFrame.",
    )
    rn.add_argument("dirs", nargs="*", default=["runs"], metavar="DIR", help="default: runs")
    fmt = rn.add_mutually_exclusive_group()
    fmt.add_argument("--csv", action="store_true", help="CSV on stdout (pandas.read_csv)")
    fmt.add_argument("--json", action="store_true", help="JSON list of rows on stdout")
    rn.add_argument("--sort", default="path", help="column to sort by (default path)")
    rn.set_defaults(func=cmd_runs)


def _plot_parser(sub) -> None:
    """``rlsweep plot``: learning curves of runs."""
    pl = sub.add_parser(
        "plot",
        help="plot return against episode for runs",
        description="Mean across seeds with a shaded ±1 std band, one line per run, saved as PNG.",
    )
    pl.add_argument("runs", nargs="+", metavar="RUN", help="run folders")
    pl.add_argument("--out", default="curves.png", help="PNG file (default curves.png)")
    pl.add_argument("--title", default=None)
    pl.add_argument("--smooth", type=int, default=1, help="moving-average window (episodes)")
    pl.add_argument(
        "--x",
        choices=("episode", "steps"),
        default="episode",
        help="x axis: episode (default) or environment steps per seed, which compares "
        "agents sample for sample (PPO against DQN)",
    )
    _add_task_options(pl)
    pl.set_defaults(func=cmd_plot)


def _checkpoint_every(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{text} is out of range; must be >= 0 (0: never)")
    return v


def _devices(value: str) -> int | None:
    if value == "all":
        return None
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"give a positive count or 'all', not {value!r}")
    return n


def _add_devices_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--devices",
        type=_devices,
        default=None,
        metavar="N|all",
        help="local accelerators a population's members are sharded over (default all; "
        "a CPU runs one program per member in threads instead)",
    )


def _with_devices(args: argparse.Namespace, run):
    """``run()`` with ``--devices`` in force (``EngineOptions.devices``): checked against
    the devices this process sees before anything trains."""
    n = getattr(args, "devices", None)
    if n is None:
        return run()
    import jax  # only where --devices is given

    from rlsweep.engine.options import current, engine_options

    backend, have = jax.default_backend(), jax.local_device_count()
    if backend == "cpu" and n > 1:
        raise ConfigError(
            f"--devices {n}: on a CPU the members run as one program each, in threads over "
            "the cores; --devices counts accelerators"
        )
    if n > have:
        raise ConfigError(f"--devices {n}: this process sees {have} {backend} device(s)")
    with engine_options(dataclasses.replace(current(), devices=n)):
        return run()


def _add_heartbeat_option(p: argparse.ArgumentParser, help: str) -> None:
    """``--heartbeat S`` of the commands whose workers meet in a storage (tune, report)."""
    p.add_argument("--heartbeat", type=int, default=10, metavar="S", help=help)


def _check_heartbeat(args: argparse.Namespace) -> None:
    if args.heartbeat < 1:
        raise ConfigError(f"--heartbeat must be a positive number of seconds, got {args.heartbeat}")


def _add_distributed_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "one population over many processes (jax.distributed; every process runs the same "
        "command, the first writes the run folder, and --out must be a folder they share)"
    )
    g.add_argument(
        "--distributed",
        action="store_true",
        help="join the processes JAX finds on SLURM or Open MPI",
    )
    g.add_argument("--coordinator", metavar="HOST:PORT", help="the first process's address")
    g.add_argument("--processes", type=int, metavar="N", help="how many processes")
    g.add_argument("--process-id", type=int, metavar="I", help="this process's index, 0..N-1")


def _with_distributed(args: argparse.Namespace, run):
    """``run()`` as one process of a population of several (``engine.distributed``), where
    ``--distributed`` or ``--coordinator`` is given: the members vmapped in one program,
    sharded over every process's devices."""
    given = (getattr(args, "coordinator", None), getattr(args, "processes", None),
             getattr(args, "process_id", None))  # fmt: skip
    if not getattr(args, "distributed", False) and all(x is None for x in given):
        return run()
    if getattr(args, "devices", None) is not None:
        raise ConfigError("--devices with --distributed: the population spans every device")
    from rlsweep.engine import distributed  # JAX: only where it is asked for
    from rlsweep.engine.options import current, engine_options

    distributed.initialize(*given)
    with engine_options(dataclasses.replace(current(), unroll=False, shards=1)):
        return run()


def _add_checkpoint_options(p: argparse.ArgumentParser) -> None:
    _add_devices_option(p)
    p.add_argument(
        "--checkpoint-every",
        type=_checkpoint_every,
        default=60.0,
        metavar="SECONDS",
        help="save the training state this often, between chunks (default 60; 0: never); "
        "rerunning the same command after a kill resumes from it exactly",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="discard a checkpoint left by a killed run and start from episode 0",
    )


def _algo_help() -> str:
    return " or ".join(algorithm_names()) + " (more with --algo-module)"


def _values_of(flag: str, argv: list[str]) -> list[str]:
    """The values ``argv`` gives ``flag`` (``--flag V`` or ``--flag=V``), read before the
    parser exists."""
    out = []
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            out.append(argv[i + 1])
        elif a.startswith(flag + "="):
            out.append(a.split("=", 1)[1])
    return out


def _algo_modules_in(argv: list[str]) -> list[str]:
    """The ``--algo-module`` values of ``argv``: imported before the parser is built, so
    that the algorithms they register have their ``--algo`` choice and options."""
    return _values_of("--algo-module", argv)


def _help_algo(argv: list[str]) -> str | None:
    """The ``--algo`` of a ``--help`` request (its help lists that algorithm's options)."""
    if not any(a in ("-h", "--help") for a in argv):
        return None
    return next((n for n in _values_of("--algo", argv) if n in ALGORITHMS), None)


def main(argv: list[str] | None = None) -> int:
    if hasattr(signal, "SIGPIPE"):  # `rlsweep presets | head` ends quietly
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    try:
        import_algo_modules(_algo_modules_in(sys.argv[1:] if argv is None else list(argv)))
    except ConfigError as e:
        print(f"rlsweep: error: {e}", file=sys.stderr)
        return 2
    words = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_help_algo(words))
    args = parser.parse_args(argv)
    try:
        if getattr(args, "env_module", None):
            from rlsweep.envs.gym_host import import_env_modules  # rlsweep.envs loads JAX

            import_env_modules(args.env_module)
        return _with_distributed(args, lambda: _with_devices(args, lambda: args.func(args)))
    except ConfigError as e:
        print(f"rlsweep: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rlsweep: aborted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
