"""A population's ``init`` compiled as JAX writes it and with its independent Threefry
hashes computed together (``rlsweep.engine.cpu.threefry_batch``), side by side.

    python benchmarks/init_hashes.py [--repeats 3] [--members 1,5]

Each row traces, lowers and compiles the init of a population (the persistent cache off,
a fresh function each time, so every compile is real), ``--repeats`` times each way,
alternating, with Threefry lowered unrolled as the engine lowers it; the table shows
every run's seconds, the ratio of the medians, the hashes in each program (key
operations and hashes as written; hashes once batched) and whether both give the same
initial state bit for bit.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

os.environ["RLSWEEP_COMPILE_CACHE"] = "0"
import jax
import numpy as np

from rlsweep import make_config
from rlsweep.engine.cpu.threefry import unrolled_threefry
from rlsweep.engine.cpu.threefry_batch import batch_threefry, hash_counts
from rlsweep.engine.population import Population, init_members

CASES = {
    "DQN H256 B64": ("dqn", "CartPole-v1", dict(hidden_dim=256, batch_size=64)),
    "REINFORCE + TD(0) H128": ("reinforce", "CartPole-v1", dict(hidden_dim=128, baseline="td0")),
    "PPO": ("ppo", "CartPole-v1", {}),
    "SAC": ("sac", "Pendulum-v1", {}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--members", default="1,5")
    args = ap.parse_args()
    print(f"JAX {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} cores")
    jax.jit(lambda k: jax.random.normal(k, (3,))).lower(jax.random.PRNGKey(0)).compile()
    print(f"{'init of':<24}{'members':>8}  {'as written s':<20}{'batched s':<20}{'ratio':>6}"
          f"{'hashes':>10}  same state")  # fmt: skip
    for name, (algo, env, kw) in CASES.items():
        for m in (int(x) for x in args.members.split(",")):
            cfg = make_config(algo, env=env, episodes=300, eval_episodes=0, **kw)
            pop = Population([cfg] * m, list(range(m)))
            init = functools.partial(init_members, pop.program.init)  # as the engine's
            times: dict[str, list[float]] = {"plain": [], "batched": []}
            outs = {}
            for _ in range(args.repeats):
                for mode in times:
                    fn = batch_threefry(init) if mode == "batched" else (lambda *a, f=init: f(*a))
                    with unrolled_threefry():
                        t0 = time.perf_counter()
                        exe = jax.jit(fn).lower(pop.keys, pop.hp).compile()
                        times[mode].append(time.perf_counter() - t0)
                    outs[mode] = exe(pop.keys, pop.hp)
            same = all(
                np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
                for x, y in zip(*(jax.tree.leaves(outs[k]) for k in times), strict=True)
            )
            hashes = "{} -> {}".format(*hash_counts(init, pop.keys, pop.hp))
            p, b = (float(np.median(times[k])) for k in times)
            runs = {k: ", ".join(f"{t:.2f}" for t in v) for k, v in times.items()}
            print(f"{name:<24}{m:>8}  {runs['plain']:<20}{runs['batched']:<20}{b / p:>5.2f}x"
                  f"{hashes:>10}  {same}")  # fmt: skip


if __name__ == "__main__":
    main()
