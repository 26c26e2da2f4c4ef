"""Compile time against the count of members.

    python benchmarks/compile_members.py [--members 1,5,16,32] [--algos dqn,reinforce,ppo]
                                         [--episodes 60]

For each algorithm (DQN H256 B64, REINFORCE + TD(0) H128, PPO's defaults, on CartPole-v1)
and each count of members, with the persistent cache off and the engine's cache of
compiled programs emptied, so every compilation is a real one:

- the population as the engine lays it out on this machine (``make_population``: on a
  CPU one program per member): how many programs, how many distinct ones, and the
  seconds its chunk programs take to lower and compile (``compile``) beside its init's;
- ONE program holding all the members (``Population``), lowered as the engine lowers it
  (``unrolled_threefry``): the seconds spent lowering and compiling and the StableHLO's
  size in operations.

``--episodes`` (default 60): the members' budget. REINFORCE + TD(0)'s program holds its
gradient-variance probe (every 50th episode) only where the run reaches it, so 60 gives
the program a full run compiles and 40 a short run's.
"""

from __future__ import annotations

import argparse
import os
import re
import time

import jax
import jax.numpy as jnp

from rlsweep import make_config
from rlsweep.engine import population
from rlsweep.engine.cpu.threefry import unrolled_threefry
from rlsweep.engine.population import Population, make_population

WORKLOADS = {
    "dqn": ("DQN H256 B64", dict(hidden_dim=256, batch_size=64)),
    "reinforce": ("REINFORCE + TD(0) H128", dict(baseline="td0", hidden_dim=128)),
    "ppo": ("PPO defaults", {}),
}


def engine_layout(
    algo: str, kw: dict, members: int, episodes: int
) -> tuple[int, int, float, float]:
    """(programs, distinct programs, init seconds, chunk compile seconds) of the
    population ``make_population`` builds."""
    population._PROGRAMS.clear()
    cfg = make_config(algo, env="CartPole-v1", episodes=episodes, eval_episodes=0, **kw)
    pop = make_population([cfg] * members, list(range(members)))
    t0 = time.perf_counter()
    carry = pop.init()
    init_s = time.perf_counter() - t0
    compile_s = pop.compile(carry)
    parts = getattr(pop, "parts", [pop])
    return len(parts), len({p.padded_size for p in parts}), init_s, compile_s


def one_program(algo: str, kw: dict, members: int, episodes: int) -> tuple[float, float, int]:
    population._PROGRAMS.clear()
    cfg = make_config(algo, env="CartPole-v1", episodes=episodes, eval_episodes=0, **kw)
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
    ap.add_argument("--episodes", type=int, default=60)
    args = ap.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)
    counts = [int(x) for x in args.members.split(",")]
    print(f"JAX {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} cores")
    print(f"{'':<26}{'':>8} | {'as the engine lays it out':<34} | {'one program of them all':<29}")
    print(
        f"{'program':<26}{'members':>8} | {'programs':>9}{'distinct':>9}{'init s':>8}"
        f"{'chunk s':>8} | {'lower s':>9}{'compile s':>11}{'HLO ops':>9}"
    )
    for algo in args.algos.split(","):
        name, kw = WORKLOADS[algo]
        for m in counts:
            n, distinct, init_s, chunk_s = engine_layout(algo, kw, m, args.episodes)
            lower_s, compile_s, ops = one_program(algo, kw, m, args.episodes)
            print(
                f"{name:<26}{m:>8} | {n:>9}{distinct:>9}{init_s:>8.2f}{chunk_s:>8.2f} | "
                f"{lower_s:>9.2f}{compile_s:>11.2f}{ops:>9}",
                flush=True,
            )


if __name__ == "__main__":
    main()
