"""Memory per member of the fused engine: the carry and the compiled chunk program.

    python benchmarks/memory.py [--members 1 8 32] [--workloads dqn-cp dqn-ac rf-128 rf-256]

For each workload and population size M it builds a ``Population`` (episodes=500), calls
``pop.init()`` and reports

* the carry pytree (sum of leaf ``nbytes``), split into replay / agent (params, target
  parameters, optimiser state) / episode logs / other (environment state, observation,
  keys, counters), and the per-member hyperparameters;
* the compiled chunk's ``memory_analysis()`` (argument, output, alias, temp sizes; peak
  where the backend reports one), compiled as ``Population.compile`` does (the carry
  donated).

Per member is the slope between the smallest and the largest M ((M_max - M_min) members
apart), so the fixed part (code, scalars, the backend's own buffers) is the intercept.
The carry has the member axis on every leaf, so its per-member size is exact; the temp
size depends on the backend's buffer assignment and is only meaningful for the backend it
was compiled for (``jax.default_backend()`` is printed).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp

from rlsweep import make_config
from rlsweep.engine.population import Population

WORKLOADS = {
    # The report's presets (src/rlsweep/presets): shapes are what matters here.
    "dqn-cp": (
        "DQN CartPole H256 B64 N10000",
        dict(algo="dqn", env="CartPole-v1", hidden_dim=256, batch_size=64, buffer_size=10_000),
    ),
    "dqn-ac": (
        "DQN Acrobot H512 B128 N10000",
        dict(algo="dqn", env="Acrobot-v1", hidden_dim=512, batch_size=128, buffer_size=10_000),
    ),
    "rf-128": (
        "REINFORCE+TD(0) CartPole H128",
        dict(algo="reinforce", env="CartPole-v1", baseline="td0", hidden_dim=128),
    ),
    "rf-256": (
        "REINFORCE+TD(0) Acrobot H256",
        dict(algo="reinforce", env="Acrobot-v1", baseline="td0", hidden_dim=256),
    ),
    # beyond the seed's tasks: MinAtar's 10x10x4 observations in DQN's replay, SAC's buffer
    "dqn-minatar": (
        "DQN Breakout-MinAtar H256 B64 N10000",
        dict(algo="dqn", env="Breakout-MinAtar", hidden_dim=256, batch_size=64, buffer_size=10_000),
    ),
    "sac-pendulum": (
        "SAC Pendulum H256 B256 N100000",
        dict(algo="sac", env="Pendulum-v1"),
    ),
}

STATS = ("argument", "output", "alias", "temp", "peak")


def tree_bytes(tree) -> int:
    return int(sum(x.nbytes for x in jax.tree.leaves(tree)))


def carry_breakdown(carry) -> dict[str, int]:
    """Bytes of the carry by part: DQN's (a ``StepCarry`` of ``dqn.Agent``), SAC's
    (``sac.Agent``) or REINFORCE's (a ``StepCarry`` of ``reinforce.Agent``, whose episode's
    trajectory counts as "replay")."""
    total = tree_bytes(carry)
    parts: dict[str, int] = {}
    if hasattr(carry.agent, "log_alpha"):  # SAC: actor, twin critics, their targets
        a = carry.agent
        parts["replay"] = tree_bytes(a.replay)
        parts["params"] = tree_bytes(a.params)
        parts["target"] = tree_bytes(a.target)
        parts["optim"] = tree_bytes(a.opt) + tree_bytes(a.log_alpha)
    elif hasattr(carry.agent, "replay"):  # DQN
        a = carry.agent.dqn
        parts["replay"] = tree_bytes(carry.agent.replay)
        parts["params"] = tree_bytes(a.params)
        parts["target"] = tree_bytes(a.target_params)
        parts["optim"] = tree_bytes(a.opt_state)
    else:  # REINFORCE (value network only with the TD(0) baseline)
        a = carry.agent.learner
        parts["replay"] = tree_bytes((carry.agent.obs, carry.agent.action, carry.agent.reward))
        parts["params"] = tree_bytes(a.policy_params) + tree_bytes(a.value_params)
        parts["target"] = 0
        parts["optim"] = tree_bytes(a.policy_opt) + tree_bytes(a.value_opt)
    parts["logs"] = tree_bytes(carry.log)
    parts["other"] = total - sum(parts.values())
    parts["carry"] = total
    return parts


def memory_stats(compiled) -> dict[str, int | None]:
    """The compiled program's memory analysis; None where this JAX/backend lacks a field."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # some backends do not implement it
        ma = None
    out: dict[str, int | None] = {}
    for name in STATS:
        attr = f"{name}_size_in_bytes" if name != "peak" else "peak_memory_in_bytes"
        value = getattr(ma, attr, None) if ma is not None else None
        out[name] = int(value) if value is not None else None
    return out


def measure(spec: dict, members: int) -> dict:
    cfgs = [make_config(**spec, episodes=500) for _ in range(members)]
    pop = Population(cfgs, list(range(members)))
    carry = pop.init()
    parts = carry_breakdown(carry)
    parts["hp"] = tree_bytes(pop.hp)
    t0 = time.perf_counter()
    compiled = (
        jax.jit(pop.program.chunk, donate_argnums=(0,))
        .lower(carry, pop.hp, jnp.int32(1), jnp.int32(0))
        .compile()
    )
    parts["compile_s"] = time.perf_counter() - t0
    parts.update(memory_stats(compiled))
    # device footprint of one chunk call: inputs + outputs not aliased to inputs + temps
    if None not in (parts["argument"], parts["output"], parts["alias"], parts["temp"]):
        parts["total"] = parts["argument"] + parts["output"] - parts["alias"] + parts["temp"]
    else:
        parts["total"] = None
    return parts


COLUMNS = (
    "replay", "params", "target", "optim", "logs", "other", "carry", "hp",
    "argument", "output", "alias", "temp", "peak", "total",
)  # fmt: skip


def fmt(v) -> str:
    if v is None:
        return "n/a"
    if abs(v) >= 1e6:
        return f"{v / 1e6:,.2f} MB"
    if abs(v) >= 1e3:
        return f"{v / 1e3:,.1f} kB"
    return f"{v:,.0f} B"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=list(WORKLOADS))
    ap.add_argument(
        "--budget-gb", type=float, default=80.0, help="device memory for the 'fit' column"
    )
    args = ap.parse_args()
    ms = sorted(set(args.members))
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"JAX {jax.__version__} {jax.default_backend()} backend, {jax.devices()[0]}"
    )
    print("# sizes in bytes (1 MB = 1e6 B); 'total' = argument + output - alias + temp")
    header = "| workload | M | " + " | ".join(COLUMNS) + " | compile s |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    summary = []
    for name in args.workloads:
        label, spec = WORKLOADS[name]
        rows = {}
        for m in ms:
            rows[m] = r = measure(spec, m)
            cells = " | ".join(fmt(r[c]) for c in COLUMNS)
            print(f"| {label} | {m} | {cells} | {r['compile_s']:.1f} |", flush=True)
        lo, hi = ms[0], ms[-1]
        if hi > lo:
            per, fixed = {}, {}
            for c in COLUMNS:
                a, b = rows[lo][c], rows[hi][c]
                if a is None or b is None:
                    per[c] = fixed[c] = None
                else:
                    per[c] = (b - a) / (hi - lo)
                    fixed[c] = a - lo * per[c]
            print(f"| {label} | per member | " + " | ".join(fmt(per[c]) for c in COLUMNS) + " | |")
            print(f"| {label} | fixed | " + " | ".join(fmt(fixed[c]) for c in COLUMNS) + " | |")
            summary.append((label, per, fixed))
    if summary:
        budget = args.budget_gb * 1e9
        print(f"\n# members in {args.budget_gb:g} GB by arithmetic (not a device measurement)")
        print("| workload | carry/member | carry+temp/member | fixed | members (carry only) "
              "| members (carry+temp) |")  # fmt: skip
        print("|---|---:|---:|---:|---:|---:|")
        for label, per, fixed in summary:
            carry = per["carry"] + per["hp"]
            both = per["total"] if per["total"] is not None else None
            fx = fixed["total"] if fixed["total"] is not None else 0.0
            n_carry = int(budget // carry)
            n_both = int((budget - fx) // both) if both else None
            print(
                f"| {label} | {fmt(carry)} | {fmt(both)} | {fmt(fx)} | {n_carry:,} | "
                f"{'n/a' if n_both is None else f'{n_both:,}'} |"
            )


if __name__ == "__main__":
    main()
