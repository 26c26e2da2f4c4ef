"""Compile time of a population's ``init`` at XLA's default LLVM level and at -O1, side
by side, and whether the two give the same initial state bit for bit.

    python benchmarks/init_compile.py [--repeats 3]

Each row lowers the init of a 2-member population once and compiles it ``--repeats``
times at each level, alternating (the persistent cache off, so every compile is real);
the table shows the median seconds and the ratio.

Compare states with ``equal_nan``: a state holds a log whose unwritten rows are NaN, and
``np.array_equal`` without it calls two runs of one executable different. Compared so,
every row is the same state at both levels. The engine keeps the default level: -O1
makes no visible difference to the quick study or the suite (docs/benchmarks.md,
"Compilation").

PPO's init, vmapped over members, sometimes never finished running on jaxlib 0.10.2's CPU
runtime (4 of 10 runs of this script, and once through the engine's own call): LAPACK's
batched QR waits on XLA's thread pool for tasks no free thread can run. The engine
initialises members one at a time (``population.init_members``), as this script does.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

os.environ["RLSWEEP_COMPILE_CACHE"] = "0"  # every compilation is a real one
import jax
import numpy as np

from rlsweep import make_config
from rlsweep.engine.population import Population, init_members

# LLVM at -O1: tried for inits (they run once, so only their compile time matters); not
# used (the module docstring says why).
RUN_ONCE_OPTIONS = {"xla_backend_optimization_level": 1}

CASES = {
    "DQN H64 B32": ("dqn", dict(hidden_dim=64, batch_size=32)),
    "DQN H256 B64": ("dqn", dict(hidden_dim=256, batch_size=64)),
    "REINFORCE + TD(0) H128": ("reinforce", dict(hidden_dim=128, baseline="td0")),
    "PPO": ("ppo", dict()),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"JAX {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} cores")
    print(f"{'init of':<24}{'default s':>11}{'-O1 s':>9}{'ratio':>8}  same state")
    for name, (algo, kw) in CASES.items():
        cfg = make_config(algo, env="CartPole-v1", episodes=10, eval_episodes=0, **kw)
        pop = Population([cfg, cfg], [0, 1])
        init = functools.partial(init_members, pop.program.init)  # as the engine's
        lowered = jax.jit(init).lower(pop.keys, pop.hp)
        times: dict[str, list[float]] = {"default": [], "O1": []}
        for _ in range(args.repeats):
            for level, opts in (("default", None), ("O1", RUN_ONCE_OPTIONS)):
                t0 = time.perf_counter()
                exe = lowered.compile(compiler_options=opts) if opts else lowered.compile()
                times[level].append(time.perf_counter() - t0)
                out = exe(pop.keys, pop.hp)
                times.setdefault(f"out-{level}", out)
        a, b = (jax.tree.leaves(times[f"out-{k}"]) for k in ("default", "O1"))
        same = all(
            np.array_equal(  # equal_nan: a log's unwritten rows are NaN
                *(
                    np.asarray(
                        jax.random.key_data(v)
                        if jax.dtypes.issubdtype(v.dtype, jax.dtypes.prng_key)
                        else v
                    )
                    for v in (x, y)
                ),
                equal_nan=True,
            )
            for x, y in zip(a, b)
        )
        d, o = np.median(times["default"]), np.median(times["O1"])
        print(f"{name:<24}{d:>11.2f}{o:>9.2f}{d / o:>7.2f}x  {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
