"""Compile time of one shard's chunk program against its count of members.

    python benchmarks/compile_members.py [--members 1,5,16,32] [--algos dqn,reinforce,ppo]

For each algorithm (DQN H256 B64, REINFORCE + TD(0) H128, PPO's defaults, on CartPole-v1)
and each count of members, lowers the chunk program of ONE shard holding that many
members, as the engine lowers it (``unrolled_threefry``), and compiles it with the
persistent cache off, so every compilation is a real one. Prints the seconds spent
lowering and compiling and the StableHLO's size in operations.
"""

from __future__ import annotations

import argparse
import os
import re
import time

import jax
import jax.numpy as jnp

from rlsweep import make_config
from rlsweep.engine.cpu.threefry import unrolled_threefry
from rlsweep.engine.population import Population

WORKLOADS = {
    "dqn": ("DQN H256 B64", dict(hidden_dim=256, batch_size=64)),
    "reinforce": ("REINFORCE + TD(0) H128", dict(baseline="td0", hidden_dim=128)),
    "ppo": ("PPO defaults", {}),
}


def measure(algo: str, kw: dict, members: int) -> tuple[float, float, int]:
    cfg = make_config(algo, env="CartPole-v1", episodes=20, eval_episodes=0, **kw)
    pop = Population([cfg] * members, list(range(members)))
    carry = pop.init()
    t0 = time.perf_counter()
    with unrolled_threefry():
        lowered = jax.jit(pop.program.chunk, donate_argnums=(0,)).lower(
            carry, pop.hp, jnp.int32(1), jnp.int32(0)
        )
    lower_s = time.perf_counter() - t0
    ops = len(re.findall(r"^\s*(?:%\S+ = )?\"?[a-z_]+\.[a-z_]+", lowered.as_text(), re.M))
    t0 = time.perf_counter()
    lowered.compile()
    return lower_s, time.perf_counter() - t0, ops


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--members", default="1,5,16,32")
    ap.add_argument("--algos", default="dqn,reinforce,ppo")
    args = ap.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)
    counts = [int(x) for x in args.members.split(",")]
    print(f"JAX {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} cores")
    print(f"{'program':<26}{'members':>8}{'lower s':>9}{'compile s':>11}{'HLO ops':>9}")
    for algo in args.algos.split(","):
        name, kw = WORKLOADS[algo]
        for m in counts:
            lower_s, compile_s, ops = measure(algo, kw, m)
            print(f"{name:<26}{m:>8}{lower_s:>9.2f}{compile_s:>11.2f}{ops:>9}", flush=True)


if __name__ == "__main__":
    main()
