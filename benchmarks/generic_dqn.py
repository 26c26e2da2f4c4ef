"""What DQN's tuned host driver buys over the host engine's generic cycle.

    python benchmarks/generic_dqn.py [--rounds 12] [--host-episodes 40]

DQN implements the whole algorithm contract. The fused engine trains it through the
generic step program (``engine.step.StepProgram``; its speed against the tuned program it
replaced is ``throughput.py``'s, run at both commits: docs/scaling.md, "DQN on the
generic cycle"). The host engine still has a tuned driver, ``DQNHostDriver``, which the
generic ``LaneHostPopulation`` computes bit for bit
(``tests/test_dqn.py::test_dqn_on_the_generic_cycle_computes_what_its_tuned_host_driver_computes``).
This prints both engines' environment steps per second on Gymnasium's CartPole-v1, side
by side in one run, alternating: the tuned driver against the generic cycle, vmapped (as
the driver) and member by member (the CPU default).
"""

from __future__ import annotations

import argparse
import os
import time

from rlsweep.algos.base import Algorithm
from rlsweep.algos.builtin import DQN
from rlsweep.config import make_config
from rlsweep.engine.host import HostPopulation

TUNED = DQN.host_driver


def use(generic: bool) -> None:
    DQN.host_driver = Algorithm.host_driver if generic else TUNED


def host_rate(episodes: int, by_member: bool) -> float:
    os.environ["RLSWEEP_UNROLL"] = "1" if by_member else "0"
    try:
        cfg = make_config("dqn", env="CartPole-v1", backend="host", hidden_dim=64,
                          batch_size=32, buffer_size=10000, episodes=episodes, eval_episodes=0,
                          epsilon_decay=0.98, target_update=10, lr=1e-3)  # fmt: skip
        res = HostPopulation([cfg] * 3, [0, 1, 2]).run()
    finally:
        del os.environ["RLSWEEP_UNROLL"]
    return float(res.total_steps.sum() / res.train_time_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--host-episodes", type=int, default=40)
    args = ap.parse_args()
    t0 = time.perf_counter()
    host: dict[str, list[float]] = {}
    for _ in range(args.rounds // 4):  # tuned, generic vmapped, generic by member, in turn
        for name, generic, by_member in (("tuned", 0, 0), ("vmapped", 1, 0), ("member", 1, 1)):
            use(bool(generic))
            host.setdefault(name, []).append(host_rate(args.host_episodes, bool(by_member)))
    use(False)
    tuned = max(host["tuned"])
    rows = [
        ("host, 3 seeds, generic vmapped", tuned, max(host["vmapped"])),
        ("host, 3 seeds, generic by member", tuned, max(host["member"])),
    ]
    print(f"{'engine':<36}{'tuned steps/s':>15}{'generic steps/s':>17}{'generic/tuned':>15}")
    for name, a, b in rows:
        print(f"{name:<36}{a:>15,.0f}{b:>17,.0f}{b / a:>14.2f}x")
    print(f"\nbest of {args.rounds // 4} alternating runs each; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
