"""Throughput of the fused engine on CartPole-v1, populations of 1, 5 and 20 members.

    python benchmarks/throughput.py [--populations 1 5 20] [--seconds 6] [--rounds 30]
        [--algos dqn reinforce ppo]

Prints one table: environment steps per second (all members together) for Dueling DQN
(hidden 256, batch 64, one update per environment step), REINFORCE with the TD(0)
baseline (hidden 128, the report's CartPole preset) and PPO (its defaults: 8 copies x 32
steps per rollout, 20 epochs; steps count every copy's); for DQN also the FLOP rate of the
training step's matrix products beside the rate this machine reaches on the bare matrix
products of the same shapes (the ceiling), measured in the same run, round by round.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep import make_config
from rlsweep.engine.population import make_population

DQN = dict(hidden_dim=256, batch_size=64, lr=0.003181, epsilon_decay=0.9962, target_update=10)
REINFORCE = dict(baseline="td0", hidden_dim=128, lr_policy=0.00228, lr_value=0.002119)
PPO: dict = {}  # the defaults
KWARGS = {"dqn": DQN, "reinforce": REINFORCE, "ppo": PPO}
WARM = {"dqn": 200, "reinforce": 5, "ppo": 64}  # DQN: past batch_size, so updates happen
PROBE = {"dqn": 50, "reinforce": 5, "ppo": 64}  # PPO: two rollouts


def dqn_gemms(obs_dim: int, n_actions: int, hidden: int, batch: int):
    """(m, k, n) of every matrix product of one DQN member's environment step:
    acting (1 row), online forward, target forward, backward (weights and inputs)."""
    half = hidden // 2
    layers = [
        (obs_dim, hidden),
        (hidden, hidden),
        (hidden, half),
        (half, 1),
        (hidden, half),
        (half, n_actions),
    ]
    out = [(1, i, o) for i, o in layers]  # act: forward of one observation
    out += [(batch, i, o) for i, o in layers] * 2  # online on s, target on s'
    for j, (i, o) in enumerate(layers):
        out.append((i, batch, o))  # dW = x^T dy
        if j > 0:
            out.append((batch, o, i))  # dx = dy W^T (not needed for the input layer)
    return out


def gemm_flops(gemms) -> int:
    return sum(2 * m * k * n for m, k, n in gemms)


def bare_gemm_loop(gemms, members: int, shards: int, iters: int):
    """A callable that runs exactly these products ``iters`` times for ``members`` members
    the way the engine runs them: the members spread over ``shards`` threads (one compiled
    loop each, as the engine's shards), each member's products written out one by one (as
    the CPU engine's unrolled update). A scalar carried through every product keeps XLA
    from hoisting or skipping any of them. Calling it returns the seconds it took."""
    per = [len(r) for r in np.array_split(np.arange(members), shards) if len(r)]

    def loop(n_members):
        keys = jax.random.split(jax.random.PRNGKey(0), len(gemms))
        a = [jax.random.normal(k, (n_members, m, kk)) for k, (m, kk, n) in zip(keys, gemms)]
        b = [jax.random.normal(k, (n_members, kk, n)) * 0.01 for k, (m, kk, n) in zip(keys, gemms)]

        def body(_, acc):
            for i in range(n_members):
                for x, w in zip(a, b):
                    acc = acc + jnp.sum(jnp.matmul(x[i] + acc * 1e-30, w[i])) * 1e-30
            return acc

        f = jax.jit(lambda: jax.lax.fori_loop(0, iters, body, jnp.float32(0)))
        f().block_until_ready()
        return f

    fns = [loop(n) for n in per]
    pool = ThreadPoolExecutor(len(fns))

    def run() -> float:
        t0 = time.perf_counter()
        list(pool.map(lambda f: f().block_until_ready(), fns))
        return time.perf_counter() - t0

    return run


def measure(algo: str, members: int, seconds: float, rounds: int) -> dict:
    """Steps/s of ``rounds`` timed chunks of about ``seconds / rounds`` each; for DQN each
    chunk is followed at once by the bare products of the same number of steps, so that
    each round's ratio compares engine and ceiling under the same machine conditions (a
    shared machine drifts by tens of percent within a minute)."""
    cfg = make_config(algo, episodes=100_000, eval_episodes=0, **KWARGS[algo])
    pop = make_population([cfg] * members, list(range(members)))
    carry = pop.init()
    compile_s = pop.compile(carry)
    carry = pop.advance(carry, WARM[algo])
    jax.block_until_ready(carry)
    probe = PROBE[algo]
    t0 = time.perf_counter()
    carry = pop.advance(carry, probe)
    jax.block_until_ready(carry)
    per = (time.perf_counter() - t0) / probe
    budget = max(probe, int(seconds / rounds / max(per, 1e-6)))
    if algo == "ppo":  # whole rollouts per round
        budget = -(-budget // probe) * probe
    shards = len(getattr(pop, "parts", [pop]))
    ceiling = None
    if algo == "dqn":
        st = pop.program.static
        gemms = dqn_gemms(st.obs_dim, st.n_actions, st.hidden_dim, st.batch_size)
        flops = gemm_flops(gemms)  # per member and environment step
        ceiling = bare_gemm_loop(gemms, members, shards, budget)
        ceiling()  # warm
    rates, ceilings = [], []
    for _ in range(rounds):
        steps0 = int(np.sum(pop.view(carry, 0.0).total_steps))
        t0 = time.perf_counter()
        carry = pop.advance(carry, budget)
        jax.block_until_ready(carry)
        dt = time.perf_counter() - t0
        rates.append((int(np.sum(pop.view(carry, 0.0).total_steps)) - steps0) / dt)
        if ceiling is not None:
            ceilings.append(flops * members * budget / ceiling())
    r = dict(
        algo=algo,
        members=members,
        shards=shards,
        compile_s=compile_s,
        steps_per_s=float(np.median(rates)),
        program=pop.program,
    )
    if ceiling is not None:
        ratios = [rate * flops / c for rate, c in zip(rates, ceilings)]
        r.update(
            gflops=r["steps_per_s"] * flops / 1e9,
            ceiling=float(np.median(ceilings)) / 1e9,
            ratio=float(np.median(ratios)),
            ratio_range=(min(ratios), max(ratios)),
            # each side's least disturbed round: the usual reading of a noisy timer
            ratio_best=max(rates) * flops / max(ceilings),
        )
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--populations", type=int, nargs="+", default=[1, 5, 20])
    ap.add_argument("--seconds", type=float, default=6.0, help="timed engine seconds per row")
    ap.add_argument("--rounds", type=int, default=30, help="timed rounds per row")
    ap.add_argument("--algos", nargs="+", default=["dqn", "reinforce", "ppo"])
    args = ap.parse_args()

    dev = jax.devices()[0]
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"JAX {jax.__version__} on {jax.default_backend()} ({dev.device_kind})"
    )
    rows = [
        measure(algo, m, args.seconds, args.rounds) for algo in args.algos for m in args.populations
    ]

    head = (
        f"{'workload':<34}{'members':>8}{'shards':>7}{'compile s':>10}{'env steps/s':>13}"
        f"{'per member':>11}{'GFLOP/s':>9}{'ceiling':>9}{'of ceil.':>9}{'range':>10}{'best':>6}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        name = {
            "dqn": "Dueling DQN H256 B64, 1 upd/step",
            "reinforce": "REINFORCE + TD(0) H128",
            "ppo": "PPO 8x32, 20 epochs, H64",
        }[r["algo"]]
        extra = (
            f"{r['gflops']:9.1f}{r['ceiling']:9.1f}{r['ratio']:9.0%}"
            f"{r['ratio_range'][0]:6.0%}-{r['ratio_range'][1]:.0%}{r['ratio_best']:6.0%}"
            if "gflops" in r
            else ""
        )
        print(
            f"{name:<34}{r['members']:>8}{r['shards']:>7}{r['compile_s']:>10.1f}{r['steps_per_s']:>13,.0f}"
            f"{r['steps_per_s'] / r['members']:>11,.0f}{extra}"
        )
    print(
        "\nMedians of the timed rounds. GFLOP/s counts the matrix products of acting, the "
        "online and target forward\npasses and the backward pass; ceiling = the same "
        "products alone, for the same members over the same shard\nthreads, each product "
        "on its own, timed right after each engine round; of ceil. = median of the rounds'\n"
        "ratios, range = their smallest and largest, best = best engine round over best ceiling round."
    )


if __name__ == "__main__":
    main()
