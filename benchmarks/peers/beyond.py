"""rlsweep against rejax beyond CartPole: PPO on Breakout-MinAtar and on Pendulum-v1, DQN
on Breakout-MinAtar, side by side in one run, and DQN's speed-up from 1 to 20 members.

    benchmarks/peers/.venv/bin/python benchmarks/peers/beyond.py [--seeds 1 5]
        [--ppo-steps 250000] [--pendulum-steps 100000] [--dqn-steps 20000]
        [--scaling-steps 5000] [--members 1 5 20] [--json beyond.json]

Each (workload, seeds, tool) runs in its own process, one after another, with the same
settings in both tools: PPO as workload C (``common.PPO``: 64-64 tanh networks on the
flattened 10x10x4 image, 8 copies x 32 steps, 20 epochs) on Breakout-MinAtar and
``common.PPO_PENDULUM`` on Pendulum-v1 (Gaussian policies); DQN as workload A
(``common.DQN``: the dueling 256-256 network on the flattened image, one update per
step). Every episode runs to the task's own time limit (rlsweep's ``max_steps`` set to
it); rejax ends an episode there as a termination, rlsweep as a truncation. The tools'
remaining differences are those README.md lists for workloads A and C.

Columns: env steps/s (all seeds together, training only), compile s (cold), the mean
return of each seed's last 20 episodes (mean, and the per-seed range), and, at the
largest seed count, whether rlsweep's mean lies within rejax's per-seed range. The last
table: DQN on Breakout-MinAtar at ``--members`` seeds of ``--scaling-steps`` steps each,
env steps/s and the ratio to one member, for both tools.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common import machine, run_tool

WORKLOADS = {
    # name: (algorithm, environment, budget option)
    "ppo-breakout": ("ppo", "Breakout-MinAtar", "ppo_steps"),
    "ppo-pendulum": ("ppo", "Pendulum-v1", "pendulum_steps"),
    "dqn-breakout": ("dqn", "Breakout-MinAtar", "dqn_steps"),
}


def measure(tool: str, algo: str, env: str, seeds: int, steps: int) -> dict:
    common = ["--seeds", str(seeds), "--steps", str(steps), "--env", env]
    if tool == "rlsweep":
        r = run_tool("rlsweep_runner.py", ["--algo", algo, *common])
    elif algo == "ppo":
        r = run_tool("rejax_ppo.py", common)
    else:
        r = run_tool("rejax_dqn.py", [*common, "--net", "spec"])
    r["steps_per_s"] = r["steps"] / r["wall_s"]
    return r


def spread(r: dict) -> tuple[float, float] | None:
    seeds = [x for x in r.get("last20_per_seed") or [] if x is not None]
    return (min(seeds), max(seeds)) if seeds else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--ppo-steps", type=int, default=250_000, help="Breakout PPO steps/seed")
    ap.add_argument("--pendulum-steps", type=int, default=100_000, help="Pendulum PPO steps/seed")
    ap.add_argument("--dqn-steps", type=int, default=20_000, help="Breakout DQN steps/seed")
    ap.add_argument("--scaling-steps", type=int, default=5_000, help="DQN steps per member")
    ap.add_argument("--members", type=int, nargs="+", default=[1, 5, 20])
    ap.add_argument("--workloads", nargs="+", choices=list(WORKLOADS), default=list(WORKLOADS))
    ap.add_argument("--json", type=Path, default=None, help="write the rows (and machine) here")
    args = ap.parse_args()
    mach = machine()
    print(f"machine: {mach['cpu']}, {mach['cores']} cores ({mach['usable_cores']} usable)")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in mach["versions"].items()) + "\n")

    rows = []
    for name in args.workloads:
        algo, env, budget = WORKLOADS[name]
        for seeds in args.seeds:
            for tool in ("rlsweep", "rejax"):
                print(f"  running {name} x {seeds} seeds: {tool} ...", file=sys.stderr, flush=True)
                r = measure(tool, algo, env, seeds, getattr(args, budget))
                rows.append(dict(r, workload=name, tool=tool, seeds=seeds))
    head = (
        f"{'workload':<14}{'seeds':>6}  {'tool':<9}{'env steps/s':>12}{'rlsweep x':>10}"
        f"{'compile s':>10}{'last-20 (seed range)':>30}{'within':>8}"
    )
    print(head + "\n" + "-" * len(head))
    top = max(args.seeds)
    for i in range(0, len(rows), 2):
        ours, theirs = rows[i], rows[i + 1]
        for r in (ours, theirs):
            lo_hi = spread(r)
            ret = f"{r['last20']:.2f}" + (f" ({lo_hi[0]:.2f} to {lo_hi[1]:.2f})" if lo_hi else "")
            within = ""
            if r is ours and r["seeds"] == top and spread(theirs) and top > 1:
                lo, hi = spread(theirs)
                x = ours["last20"]
                within = "yes" if lo <= x <= hi else ("above" if x > hi else "below")
                r["within_peer_range"] = within
            ratio = ours["steps_per_s"] / r["steps_per_s"]
            print(
                f"{r['workload']:<14}{r['seeds']:>6}  {r['tool']:<9}{r['steps_per_s']:>12,.0f}"
                f"{ratio:>10.2f}{r['compile_s']:>10.1f}{ret:>30}{within:>8}"
            )

    scaling = []
    for tool in ("rlsweep", "rejax"):
        for m in args.members:
            print(f"  running DQN scaling x {m} members: {tool} ...", file=sys.stderr, flush=True)
            r = measure(tool, "dqn", "Breakout-MinAtar", m, args.scaling_steps)
            scaling.append(dict(r, tool=tool, members=m))
    print(f"\nDQN on Breakout-MinAtar, {args.scaling_steps:,} steps per member")
    head = f"{'tool':<9}{'members':>8}{'env steps/s':>13}{'vs 1 member':>13}{'compile s':>11}"
    print(head + "\n" + "-" * len(head))
    for r in scaling:
        one = next(x for x in scaling if x["tool"] == r["tool"] and x["members"] == args.members[0])
        print(
            f"{r['tool']:<9}{r['members']:>8}{r['steps_per_s']:>13,.0f}"
            f"{r['steps_per_s'] / one['steps_per_s']:>12.2f}x{r['compile_s']:>11.1f}"
        )
    print(
        "\nenv steps/s: all seeds together, training only; rlsweep x: rlsweep's env steps/s "
        "over the row's (same workload and seeds). last-20: mean return of each seed's last "
        "20 finished episodes, mean over seeds. within: rlsweep's mean inside rejax's "
        "per-seed range (yes), or above or below it."
    )
    if args.json:
        out = dict(machine=mach, args={k: str(v) for k, v in vars(args).items()}, rows=rows,
                   scaling=scaling)  # fmt: skip
        args.json.write_text(json.dumps(out, indent=2))
        print(f"rows written to {args.json}")


if __name__ == "__main__":
    main()
