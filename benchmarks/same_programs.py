"""Digest of the fused chunk program each algorithm compiles, to compare two commits.

    python benchmarks/same_programs.py       # prints one JSON line; run it at both commits

Lowers the chunk program of DQN (H256 B64), REINFORCE + TD(0) (H128) and PPO (defaults)
on CartPole-v1 at 1 and 3 members, as the engine lowers it (Threefry unrolled), and
prints a hash of each StableHLO text. A refactor that prints the same line compiles the
same programs: their steps run at the same speed and give the same values, so what
``benchmarks/throughput.py`` shows between the two commits is the machine's noise.
"""

from __future__ import annotations

import hashlib
import json

import jax
import jax.numpy as jnp

from rlsweep import make_config
from rlsweep.engine.cpu.threefry import unrolled_threefry
from rlsweep.engine.population import Population

WORKLOADS = {
    "dqn": dict(hidden_dim=256, batch_size=64),
    "reinforce": dict(baseline="td0", hidden_dim=128),
    "ppo": {},
}


def main() -> None:
    out = {}
    for algo, kw in WORKLOADS.items():
        for members in (1, 3):
            cfg = make_config(algo, env="CartPole-v1", episodes=20, eval_episodes=0, **kw)
            pop = Population([cfg] * members, list(range(members)))
            carry = pop.init()
            with unrolled_threefry():
                lowered = jax.jit(pop.program.chunk, donate_argnums=(0,)).lower(
                    carry, pop.hp, jnp.int32(1), jnp.int32(0)
                )
            out[f"{algo}/{members}"] = hashlib.sha256(lowered.as_text().encode()).hexdigest()[:16]
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
