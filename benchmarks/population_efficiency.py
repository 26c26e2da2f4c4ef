"""Population efficiency: what a program computes for members that have finished.

    python benchmarks/population_efficiency.py [--episodes 40] [--workloads acrobot cartpole tune]
    python benchmarks/population_efficiency.py --steady 1500 [--rounds 3]

Trains each workload twice, each time in a fresh process, side by side in one run:

- **before**: the engine without its two economies
  (``EngineOptions(skip_idle=False, repack=False)``): every member's update computed
  every step and masked once it has finished, members fixed to their shard;
- **after**: the default: a member with no update due skips it, shards rebalance as
  members finish (vmapped programs shrink).

Workloads (the fused engine, this machine's shards):

- ``acrobot``: the report's Acrobot-v1 DQN program, presets acrobot-dqn-mean + -max, 5
  seeds each (10 members, hidden 512, batch 128);
- ``cartpole``: the report's CartPole-v1 DQN program (hidden 256, batch 64);
- ``tune``: a batched tune group, 8 CartPole-v1 DQN trials drawn from the seed study's search
  space (fixed draw) x 2 seeds, padded to 16 members as ``rlsweep tune --batch 8`` does.

Prints one table: training wall time (compilation excluded), useful and computed
member-steps (docs/scaling.md, "Members that finish early"), population efficiency (useful
/ computed), core utilisation (useful / what the cores could have done in that time), and
whether every member's returns and lengths came out identical in both. The full 500-episode
budget (``--episodes 500``) takes about as long as the report's programs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

TUNE_TRIALS, TUNE_SEEDS = 8, 2


def configs(workload: str, episodes: int):
    from rlsweep import from_dict
    from rlsweep.presets import load_preset

    def preset(name, **kw):
        return from_dict({**load_preset(name), "episodes": episodes, "eval_episodes": 0, **kw})

    if workload in ("acrobot", "cartpole"):
        return [preset(f"{workload}-dqn-{agg}", seeds=5) for agg in ("mean", "max")]
    if workload == "tune":
        from rlsweep.tune import search_space, trial_config

        base = preset("cartpole-dqn-mean", seeds=TUNE_SEEDS)
        rng = np.random.default_rng(0)
        out = []
        for _ in range(TUNE_TRIALS):
            params = {}
            for p in search_space(base):
                if p.choices:
                    params[p.name] = p.choices[int(rng.integers(len(p.choices)))]
                elif p.log:
                    params[p.name] = float(np.exp(rng.uniform(np.log(p.low), np.log(p.high))))
                else:
                    params[p.name] = float(rng.uniform(p.low, p.high))
            # one program: keep the static fields of the base
            for k in ("hidden_dim", "batch_size", "buffer_size"):
                params.pop(k, None)
            out.append(trial_config(base, params))
        return out
    raise SystemExit(f"unknown workload {workload!r}")


STEADY = {  # all members training, none finished: what the per-member branch costs
    "cartpole": dict(preset="cartpole-dqn-mean"),
    "acrobot": dict(preset="acrobot-dqn-mean"),
}


def steady_child(workload: str, steps: int) -> None:
    """Member-steps per second of 10 members (the report's program), all active, after a
    warm-up chunk: no member finishes within the measurement."""
    import jax

    from rlsweep import from_dict
    from rlsweep.engine.population import make_population
    from rlsweep.presets import load_preset

    cfg = from_dict({**load_preset(STEADY[workload]["preset"]), "episodes": 500})
    pop = make_population([cfg] * 10, list(range(10)))
    carry = pop.init()
    pop.compile(carry)
    carry = pop.advance(carry, 300)
    jax.block_until_ready(carry)
    before = sum(int(x.sum()) for x in pop.slot_steps(carry))
    t0 = time.perf_counter()
    carry = pop.advance(carry, steps)
    jax.block_until_ready(carry)
    dt = time.perf_counter() - t0
    done = sum(int(x.sum()) for x in pop.slot_steps(carry)) - before
    print(json.dumps({"member_steps_per_s": done / dt}))


def child(workload: str, episodes: int) -> None:
    from rlsweep.experiment import train_together

    cfgs = configs(workload, episodes)
    members = sum(c.seeds for c in cfgs)
    pad = 1 << (members - 1).bit_length() if workload == "tune" else None
    runs = train_together(cfgs, evaluate=False, pad_to=pad)
    prog = runs[0].summary["program"]
    print(
        json.dumps(
            {
                "train_s": runs[0].summary["train_time_s"],
                "compile_s": runs[0].summary["compile_time_s"],
                "members": prog["members"],
                "shards": prog["shards"],
                "efficiency": prog["efficiency"],
                "returns": [r.returns.tolist() for r in runs],
                "lengths": [r.lengths.tolist() for r in runs],
            }
        )
    )


def measure(workload: str, episodes: int, mode: str, steady: int = 0) -> dict:
    extra = ["--steady", str(steady)] if steady else []
    extra += ["--before"] if mode == "before" else []
    out = subprocess.run(
        [sys.executable, __file__, "--child", workload, "--episodes", str(episodes), *extra],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--workloads", nargs="+", default=["acrobot", "cartpole", "tune"])
    ap.add_argument(
        "--steady",
        type=int,
        default=0,
        metavar="STEPS",
        help="instead: all-active throughput of the report's 10-member DQN programs, "
        "STEPS steps per measurement, rounds alternating before/after",
    )
    ap.add_argument("--rounds", type=int, default=3, help="rounds for --steady")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--before", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        from rlsweep.engine.options import EngineOptions, engine_options

        options = EngineOptions(skip_idle=not args.before, repack=not args.before)
        with engine_options(options):
            if args.steady:
                return steady_child(args.child, args.steady)
            return child(args.child, args.episodes)

    import platform

    import jax

    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__}, {args.episodes} episodes per member"
    )
    if args.steady:
        print("| program (10 members, all training) | before | after | after / before |")
        print("|---|---:|---:|---:|")
        for w in STEADY:
            rates = {"before": [], "after": []}
            for _ in range(args.rounds):
                for m in rates:
                    rates[m].append(measure(w, 0, m, args.steady)["member_steps_per_s"])
            b, a = (float(np.median(rates[m])) for m in ("before", "after"))
            print(f"| {w} | {b:,.0f} | {a:,.0f} | {a / b:.3f} |")
        print(f"(member-steps/s, median of {args.rounds} alternating rounds)")
        return None
    head = (
        "| workload | members | engine | train s | useful member-steps | computed "
        "member-steps | population efficiency | core utilisation | speed-up | "
        "same returns |"
    )
    print(head)
    print("|---" * 10 + "|")
    for w in args.workloads:
        res = {m: measure(w, args.episodes, m) for m in ("before", "after")}
        same = (
            res["before"]["returns"] == res["after"]["returns"]
            and res["before"]["lengths"] == res["after"]["lengths"]
        )
        for m, r in res.items():
            e = r["efficiency"]
            speed = res["before"]["train_s"] / r["train_s"]
            print(
                f"| {w} | {r['members']} ({r['shards']} shards) | {m} | {r['train_s']:.1f} | "
                f"{e['useful_member_steps']:,} | {e['computed_member_steps']:,} | "
                f"{e['population_efficiency']:.0%} | {e['core_utilisation']:.0%} | "
                f"{speed:.2f}x | {'yes' if same else 'NO'} |"
            )


if __name__ == "__main__":
    main()
