"""Where a chunk program's compile time goes, by XLA's own timers, and what XLA's CPU
options change.

    python benchmarks/compile_passes.py [--algos dqn,reinforce,ppo]

For each algorithm (DQN H256 B64, REINFORCE + TD(0) H128, PPO's defaults, on CartPole-v1,
one member, the persistent cache off), in a fresh process with XLA's logging timers on
(``TF_CPP_VMODULE=hlo_pass_pipeline=1,cpu_compiler=1,fusion_compiler=1,ir_compiler=1``):

- the program's lowering (JAX's trace and StableHLO) and its compile, as JAX sees them;
- XLA's HLO passes in all and the three that take longest (``HLO pass: ... time``, the
  chunk program's own pipeline only), then its code generation (``Compiling [jit_chunk]
  for CPU using JIT``: the fusion kernels' MLIR and LLVM modules);
- how many fusion kernels and LLVM modules the CPU backend emitted, and their summed
  compile time (they compile on several threads, so the sum exceeds their wall time).

Then the DQN program compiled again with each of a few of XLA's CPU options
(``Lowered.compile(compiler_options)``): its compile seconds, the run time of one chunk
of 20,000 steps, and whether that chunk's every output equals the default's bit for bit.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys

CHILD = r"""
import sys, time
import jax, jax.numpy as jnp
from rlsweep import make_config
from rlsweep.engine.population import Population
from rlsweep.engine.cpu.threefry import unrolled_threefry
jax.config.update("jax_enable_compilation_cache", False)
algo = sys.argv[1]
kw = dict(dqn=dict(hidden_dim=256, batch_size=64), reinforce=dict(baseline="td0", hidden_dim=128),
          ppo={})[algo]
pop = Population([make_config(algo, env="CartPole-v1", episodes=300, eval_episodes=0, **kw)], [0])
carry = pop.init()
pop.compile(carry)  # the engine's own compile, beside the init, done before the one timed
print("@@chunk-start", flush=True)
t0 = time.perf_counter()
with unrolled_threefry():
    low = jax.jit(pop.program.chunk, donate_argnums=(0,)).lower(carry, pop.hp, jnp.int32(1), jnp.int32(0))
t1 = time.perf_counter()
low.compile()
print(f"@@lower {t1 - t0:.2f} compile {time.perf_counter() - t1:.2f}", flush=True)
"""

OPTIONS_CHILD = r"""
import sys, time, numpy as np
import jax, jax.numpy as jnp
from rlsweep import make_config
from rlsweep.engine.population import Population
from rlsweep.engine.cpu.threefry import unrolled_threefry
jax.config.update("jax_enable_compilation_cache", False)
variants = {
    "default": {},
    "xla_llvm_disable_expensive_passes": {"xla_llvm_disable_expensive_passes": True},
    "xla_cpu_parallel_codegen_split_count=1": {"xla_cpu_parallel_codegen_split_count": 1},
    "xla_cpu_copy_insertion_use_region_analysis": {"xla_cpu_copy_insertion_use_region_analysis": True},
    "xla_backend_optimization_level=1": {"xla_backend_optimization_level": 1},
    "xla_backend_optimization_level=0": {"xla_backend_optimization_level": 0},
    "xla_cpu_use_fusion_emitters=false": {"xla_cpu_use_fusion_emitters": False},
}
cfg = make_config("dqn", env="CartPole-v1", episodes=60, eval_episodes=0, hidden_dim=256, batch_size=64)
pop = Population([cfg], [0])
carry = pop.init()
pop.compile(carry)  # the engine's own compile, beside the init, done before the ones timed
with unrolled_threefry():
    low = jax.jit(pop.program.chunk, donate_argnums=(0,)).lower(carry, pop.hp, jnp.int32(1), jnp.int32(0))
ref = None
for name, opts in variants.items():
    t0 = time.perf_counter()
    comp = low.compile(opts) if opts else low.compile()
    cs = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = comp(jax.tree.map(jnp.copy, carry), pop.hp, jnp.int32(20000), jnp.int32(0))
    jax.block_until_ready(out)
    rs = time.perf_counter() - t0
    leaves = [np.asarray(x) for x in jax.tree.leaves(out)]
    ref = ref or leaves
    same = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(ref, leaves))
    print(f"@@{name}|{cs:.2f}|{rs:.2f}|{same}", flush=True)
"""

UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0}


def _seconds(value: str, unit: str) -> float:
    return float(value) * UNITS[unit]


def passes(algo: str) -> dict:
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="0",
               TF_CPP_VMODULE="hlo_pass_pipeline=1,cpu_compiler=1,fusion_compiler=1,ir_compiler=1")  # fmt: skip
    out = subprocess.run(
        [sys.executable, "-c", CHILD, algo], env=env, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,  # one stream, in order
    )  # fmt: skip
    text = out.stdout
    text = text[text.index("@@chunk-start") :]  # the chunk program's compile only
    by_pass: collections.Counter = collections.Counter()
    total = codegen = kernels = modules = kernel_s = module_s = 0.0
    module = None  # the module whose pass pipeline the log is in
    for line in text.splitlines():
        if m := re.search(r"Running HLO pass pipeline on module (\S+):", line):
            module = m.group(1)
        elif m := re.search(r"HLO pass: (\S+) time: ([\d.]+) (us|ms|s)\b", line):
            if module == "jit_chunk":  # not the small programs compiled around it
                by_pass[m.group(1)] += _seconds(m.group(2), m.group(3))
        elif m := re.search(
            r"Running HLO passes on \[jit_chunk\] for CPU time: ([\d.]+) (us|ms|s)", line
        ):
            total = _seconds(m.group(1), m.group(2))
        elif m := re.search(r"Compiling \[jit_chunk\] for CPU using JIT time: ([\d.]+) (us|ms|s)",
                            line):  # fmt: skip
            codegen = _seconds(m.group(1), m.group(2))
        elif m := re.search(r"Compiled MLIR module: .* time: ([\d.]+) (us|ms|s)\b", line):
            kernels, kernel_s = kernels + 1, kernel_s + _seconds(m.group(1), m.group(2))
        elif m := re.search(r"Compiled LLVM module: .* time: ([\d.]+) (us|ms|s)\b", line):
            modules, module_s = modules + 1, module_s + _seconds(m.group(1), m.group(2))
    lower, compile_s = re.search(r"@@lower ([\d.]+) compile ([\d.]+)", text).groups()
    return dict(lower=float(lower), compile=float(compile_s), hlo=total, codegen=codegen,
                top=by_pass.most_common(3),
                kernels=int(kernels), kernel_s=kernel_s, modules=int(modules), module_s=module_s)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--algos", default="dqn,reinforce,ppo")
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores")
    print(f"{'program':<10}{'lower s':>8}{'compile s':>10}{'HLO passes s':>13}{'codegen s':>10}"
          f"  longest passes (s){'':<38}{'kernels (s)':>14}{'LLVM modules (s)':>18}")  # fmt: skip
    for algo in args.algos.split(","):
        r = passes(algo)
        top = ", ".join(f"{n} {t:.2f}" for n, t in r["top"])
        print(f"{algo:<10}{r['lower']:>8.2f}{r['compile']:>10.2f}{r['hlo']:>13.2f}"
              f"{r['codegen']:>10.2f}  {top:<56}"
              f"{r['kernels']:>6} ({r['kernel_s']:.1f}){r['modules']:>9} ({r['module_s']:.1f})")  # fmt: skip
    print("\nDQN H256 B64's chunk program under XLA's CPU options (one chunk of 20,000 steps):")
    out = subprocess.run([sys.executable, "-c", OPTIONS_CHILD], capture_output=True, text=True)
    print(f"{'option':<46}{'compile s':>10}{'chunk s':>9}  same outputs")
    for line in out.stdout.splitlines():
        if line.startswith("@@"):
            name, cs, rs, same = line[2:].split("|")
            print(f"{name:<46}{float(cs):>10.2f}{float(rs):>9.2f}  {same}")


if __name__ == "__main__":
    main()
