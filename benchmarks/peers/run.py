"""rlsweep against the tools a user would use instead, side by side on CartPole-v1.

    benchmarks/peers/.venv/bin/python benchmarks/peers/run.py [--dqn-steps 50000]
        [--episodes 300] [--ppo-steps 100000] [--seeds 1 5]
        [--tools rlsweep torch sb3 rejax rejax-spec] [--workloads dqn reinforce ppo]
        [--procs 2] [--torch-threads 0] [--json peers.json]

Runs every (workload, seeds, tool) one after another, each in its own process(es), and
prints one table. Workload A: Dueling DQN, hidden 256, batch 64, one update per
environment step, ``--dqn-steps`` steps per seed. Workload B: REINFORCE with the TD(0)
value baseline, hidden 128, ``--episodes`` episodes per seed. rejax runs twice: with its
own DuelingQNetwork (one dense layer per stream, about half the multiply-adds) and with
workload A's network in rejax's interface (the same work). Workload C: PPO, 64-64 tanh,
8 copies x 32 steps per rollout, 20 epochs of one minibatch, ``--ppo-steps`` steps per
seed. See README.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common import machine, run_pool, run_tool

TOOLS = ("rlsweep", "torch", "sb3", "rejax", "rejax-spec")
TOOL_NAMES = {
    "rlsweep": "rlsweep (fused)",
    "torch": "PyTorch reference",
    "sb3": "Stable-Baselines3",
    "rejax": "rejax (own net)",
    "rejax-spec": "rejax (A's net)",
}
WORKLOADS = ("dqn", "reinforce", "ppo")
WORKLOAD_NAMES = {"dqn": "A: Dueling DQN", "reinforce": "B: REINFORCE+TD(0)", "ppo": "C: PPO"}
# each tool's script per workload (None: the tool has no such algorithm)
PER_SEED_SCRIPTS = {
    ("torch", "dqn"): "torch_reference.py",
    ("torch", "reinforce"): "torch_reference.py",
    ("torch", "ppo"): "torch_ppo.py",
    ("sb3", "dqn"): "sb3_dqn.py",
    ("sb3", "ppo"): "sb3_ppo.py",
}


def measure(tool: str, workload: str, seeds: int, args) -> dict | None:
    """One row's numbers, or None where the tool has no such algorithm."""
    budget = {
        "dqn": ["--steps", str(args.dqn_steps)],
        "reinforce": ["--episodes", str(args.episodes)],
        "ppo": ["--steps", str(args.ppo_steps)],
    }[workload]
    if tool == "rlsweep":
        r = run_tool("rlsweep_runner.py", ["--algo", workload, "--seeds", str(seeds), *budget])
        return dict(r, concurrent_procs=1)
    if tool in ("rejax", "rejax-spec"):
        if workload == "ppo" and tool == "rejax":  # its own networks are workload C's
            r = run_tool("rejax_ppo.py", ["--seeds", str(seeds), *budget])
            return dict(r, concurrent_procs=1)
        if workload != "dqn":
            return None
        net = "spec" if tool == "rejax-spec" else "rejax"
        r = run_tool("rejax_dqn.py", ["--seeds", str(seeds), "--net", net, *budget])
        return dict(r, concurrent_procs=1)
    script = PER_SEED_SCRIPTS.get((tool, workload))
    if script is None:
        return None
    algo = ["--algo", workload] if script == "torch_reference.py" else []
    per_seed = [[*algo, "--seed", str(s), *budget] for s in range(seeds)]
    pool = run_pool(script, per_seed, args.procs, args.torch_threads)
    res = pool["results"]
    last = [r["last20"] for r in res if r["last20"] is not None]
    return dict(
        seeds=seeds,
        steps=sum(r["steps"] for r in res),
        episodes=sum(r["episodes"] for r in res),
        wall_s=pool["train_s"],
        pool_wall_s=pool["pool_s"],
        compile_s=None,
        last20=sum(last) / len(last) if last else None,
        last20_per_seed=[r["last20"] for r in res],
        per_seed_wall_s=[r["wall_s"] for r in res],
        torch_threads=[r["threads"] for r in res],
        concurrent_procs=min(args.procs, seeds),
    )


def fmt(x, spec: str, missing: str = "-") -> str:
    return missing if x is None else format(x, spec)


def print_table(rows: list[dict]) -> None:
    head = (
        f"{'workload':<20}{'seeds':>6}  {'tool':<19}{'wall s':>9}{'compile s':>11}"
        f"{'env steps/s':>13}{'last-20 ret':>13}{'rlsweep x':>11}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        if r.get("na"):
            cells = f"{'n/a':>9}{'n/a':>11}{'n/a':>13}{'n/a':>13}{'n/a':>11}"
        else:
            cells = (
                f"{r['wall_s']:>9.1f}{fmt(r['compile_s'], '.1f'):>11}"
                f"{r['steps_per_s']:>13,.0f}{fmt(r['last20'], '.1f'):>13}"
                f"{fmt(r['speed_ratio'], '.2f'):>11}"
            )
        print(
            f"{WORKLOAD_NAMES[r['workload']]:<20}{r['seeds']:>6}  {TOOL_NAMES[r['tool']]:<19}"
            + cells
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dqn-steps", type=int, default=50_000, help="DQN env steps per seed")
    ap.add_argument("--episodes", type=int, default=300, help="REINFORCE episodes per seed")
    ap.add_argument("--ppo-steps", type=int, default=100_000, help="PPO env steps per seed")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--tools", nargs="+", choices=TOOLS, default=list(TOOLS))
    ap.add_argument("--workloads", nargs="+", choices=WORKLOADS, default=list(WORKLOADS))
    ap.add_argument(
        "--procs",
        type=int,
        default=2,
        help="PyTorch/SB3 seed processes run at once (each with 1 torch thread when >1)",
    )
    ap.add_argument(
        "--torch-threads",
        type=int,
        default=0,
        help="torch threads of a lone PyTorch/SB3 seed process (0: torch's default)",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the rows (and machine) here")
    args = ap.parse_args()

    mach = machine()
    v = mach["versions"]
    print(f"machine: {mach['cpu']}, {mach['cores']} cores ({mach['usable_cores']} usable)")
    print("versions: " + ", ".join(f"{k} {val}" for k, val in v.items()))
    print(
        f"budgets: DQN {args.dqn_steps} env steps per seed, REINFORCE {args.episodes} "
        f"episodes per seed, PPO {args.ppo_steps} env steps per seed; seed processes {args.procs} at a time (1 torch thread each), "
        f"a lone one with {args.torch_threads or 'torch default'} threads\n",
        flush=True,
    )
    tools = [t for t in TOOLS if t in args.tools]  # rlsweep first: the ratios need it
    rows = []
    for workload in WORKLOADS:
        if workload not in args.workloads:
            continue
        for seeds in args.seeds:
            base = None
            for tool in tools:
                print(f"  running {workload} x {seeds} seeds: {tool} ...", file=sys.stderr)
                r = measure(tool, workload, seeds, args)
                row = dict(workload=workload, seeds=seeds, tool=tool)
                if r is None:
                    rows.append(dict(row, na=True))
                    continue
                row.update(r)
                row["steps_per_s"] = r["steps"] / r["wall_s"]
                if tool == "rlsweep":
                    base = row["steps_per_s"]
                row["speed_ratio"] = base / row["steps_per_s"] if base else None
                rows.append(row)
    print_table(rows)
    print(
        "\nwall s: training only (imports, set-up and, for JAX, compilation left out); for "
        "PyTorch/SB3 with several seeds, the time at least one seed process was training."
        "\nenv steps/s: all seeds together. last-20 ret: mean return of each seed's last 20 "
        "finished episodes, mean over seeds.\nrlsweep x: rlsweep's env steps/s divided by "
        "the tool's, same workload and seeds, this run (>1: rlsweep is faster)."
    )
    if args.json:
        out = dict(machine=mach, args={k: str(x) for k, x in vars(args).items()}, rows=rows)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"rows written to {args.json}")


if __name__ == "__main__":
    main()
