"""REINFORCE on the generic cycle against its episode rounds, side by side, full runs.

    python benchmarks/reinforce_cycle.py [--presets cartpole-reinforce-td0 ...]
        [--populations 5] [--episodes 0] [--repeats 2]

On a CPU REINFORCE trains on ``engine.step.StepProgram`` (members written out one by
one, up to 16 per shard); before, it ran episode-synchronous rounds
(``algos.reinforce_rounds``), which it still runs where its members are vmapped (more
than 16 per shard, a GPU). This script trains each preset (its own budget unless
``--episodes``) with both, whatever the member count (``--populations 40``: 2 shards of
20, where the cycle is vmapped), alternating repeat by repeat so the machine's drift hits
both, and prints the training seconds (compilation excluded) of each and whether the
returns are the same bit for bit (they are where the cycle's members are written out:
tests/test_reinforce.py).
"""

from __future__ import annotations

import argparse
import os
import platform

import jax
import numpy as np

from rlsweep.algos import builtin, reinforce_rounds
from rlsweep.algos.base import register
from rlsweep.config import from_dict
from rlsweep.experiment import train_together
from rlsweep.presets import load_preset

PRESETS = [
    "cartpole-reinforce", "cartpole-reinforce-td0", "acrobot-reinforce", "acrobot-reinforce-td0",
]  # fmt: skip


class Rounds(builtin.Reinforce):
    """REINFORCE with its episode rounds wherever its members are."""

    def program(self, cfg, env, obs_dim, n_actions, max_steps, members=None):
        static = self.static(cfg, obs_dim, n_actions)
        return reinforce_rounds.ReinforceProgram(
            env, static, cfg.episodes, max_steps, cfg.grad_var_every, cfg.grad_var_episodes
        )


class Cycle(builtin.Reinforce):
    """REINFORCE on the generic cycle wherever its members are (vmapped past 16 a shard)."""

    def program(self, cfg, env, obs_dim, n_actions, max_steps, members=None):
        return self.step_program(cfg, env, obs_dim, n_actions, max_steps)


def train(algo, name: str, members: int, episodes: int):
    register(algo)
    kw = {"episodes": episodes} if episodes else {}
    cfg = from_dict({**load_preset(name), "eval_episodes": 0, "seeds": members, **kw})
    (run,) = train_together([cfg], evaluate=False)
    return run.summary["train_time_s"], run.returns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=PRESETS)
    ap.add_argument("--populations", type=int, nargs="+", default=[5])
    ap.add_argument("--episodes", type=int, default=0, help="0: the preset's")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    cycle, rounds = Cycle(), Rounds()
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} {jax.default_backend()}; training seconds per repeat"
    )
    print("| preset | members | rounds s | cycle s | rounds / cycle | same returns |")
    print("|---|---:|---:|---:|---:|---|")
    try:
        for name in args.presets:
            for m in args.populations:
                r_s, c_s, same = [], [], True
                for _ in range(args.repeats):
                    t, r_ret = train(rounds, name, m, args.episodes)
                    r_s.append(t)
                    t, c_ret = train(cycle, name, m, args.episodes)
                    c_s.append(t)
                    same &= bool(np.array_equal(r_ret, c_ret))
                print(
                    f"| {name} | {m} | {', '.join(f'{x:.1f}' for x in r_s)} | "
                    f"{', '.join(f'{x:.1f}' for x in c_s)} | {sum(r_s) / sum(c_s):.2f}x | "
                    f"{'yes' if same else 'no'} |",
                    flush=True,
                )
    finally:
        register(builtin.Reinforce())


if __name__ == "__main__":
    main()
