"""rlsweep's fused engine: every seed one member of one compiled population.

    python rlsweep_runner.py --algo dqn --seeds 5 --steps 50000
    python rlsweep_runner.py --algo reinforce --seeds 5 --episodes 300
    python rlsweep_runner.py --algo ppo --seeds 5 --steps 100000
    python rlsweep_runner.py --algo ppo --env Pendulum-v1 --seeds 5 --steps 100000

The configuration is the rlsweep preset itself (cartpole-dqn-mean / cartpole-reinforce-td0)
with ``eval_episodes=0``, driven through the Python API as benchmarks/throughput.py does:
``make_population(configs, seeds)`` (on a CPU one program per member, one thread each, all
of them one compiled executable), ``init``, ``compile`` (timed apart), then ``advance``. For
DQN ``advance``'s budget counts environment steps of every member (the members step in
lockstep), for PPO steps of every member's ``num_envs`` copies; REINFORCE runs until
each member has its episodes. PPO runs rlsweep's defaults (workload C, ``common.PPO``;
``common.PPO_PENDULUM`` on Pendulum-v1), the learning rate annealed over the step budget.
``--env`` trains the same configuration on another gymnax task, its episodes running to
the task's own time limit (``common.TIME_LIMITS``). Prints one ``@@RESULT`` line.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from common import LAST_N, TIME_LIMITS, emit, ppo_settings

from rlsweep import make_config
from rlsweep.engine.population import make_population
from rlsweep.presets import load_preset

PRESETS = {"dqn": "cartpole-dqn-mean", "reinforce": "cartpole-reinforce-td0"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", choices=(*PRESETS, "ppo"), required=True)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument(
        "--steps", type=int, default=50_000, help="DQN or PPO environment steps per seed"
    )
    ap.add_argument("--episodes", type=int, default=300, help="REINFORCE episodes per seed")
    ap.add_argument("--env", default="CartPole-v1", choices=sorted(TIME_LIMITS))
    args = ap.parse_args()
    ppo = ppo_settings(args.env)
    if args.algo == "ppo":
        fields = dict(algo="ppo", **ppo, anneal_steps=args.steps)
    else:
        fields = load_preset(PRESETS[args.algo])
    fields = dict(fields, env=args.env, max_steps=TIME_LIMITS[args.env])
    if args.algo == "ppo":
        # every population step is num_envs environment steps of each member
        episodes, budget = args.steps, args.steps // ppo["num_envs"]
    elif args.algo == "dqn":
        # The episode budget only sizes the episode log and must not stop a member before
        # its step budget: no CartPole episode is shorter than one step.
        episodes, budget = args.steps, args.steps
    else:
        episodes, budget = args.episodes, 2**31 - 1  # the episode budget ends it
    cfg = make_config(**{**fields, "episodes": episodes, "eval_episodes": 0})
    seeds = list(range(args.seeds))
    pop = make_population([cfg] * len(seeds), seeds)  # sharded over the cores on a CPU
    t0 = time.perf_counter()
    carry = pop.init()  # jitted: its first call compiles too
    jax.block_until_ready(carry)
    init_s = time.perf_counter() - t0
    compile_s = pop.compile(carry)
    t0 = time.perf_counter()
    carry = pop.advance(carry, budget)
    jax.block_until_ready(carry)
    wall = time.perf_counter() - t0
    info = pop.view(carry, wall)
    per_seed = []
    for m in range(pop.size):
        n = int(info.episodes_done[m])
        per_seed.append(float(info.returns[m, max(0, n - LAST_N) : n].mean()) if n else None)
    valid = [x for x in per_seed if x is not None]
    emit(
        dict(
            seeds=len(seeds),
            steps=int(np.sum(info.total_steps)),
            episodes=int(np.sum(info.episodes_done)),
            wall_s=wall,
            compile_s=init_s + compile_s,
            last20=float(np.mean(valid)) if valid else None,
            last20_per_seed=per_seed,
            diverged=int(np.sum(info.diverged)),
            backend=jax.default_backend(),
        )
    )


if __name__ == "__main__":
    main()
