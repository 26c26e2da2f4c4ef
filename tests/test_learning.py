"""The agents clearly learn CartPole-v1 within a small budget.

Budget: 2 seeds; DQN 120 episodes (hidden 64, batch 64, lr 3.2e-3 mean / 1e-3 max,
epsilon decay 0.99, target every 10 updates); REINFORCE + TD(0) 240 episodes (hidden 64,
the report's CartPole learning rates). Threshold: the mean over seeds of the last 20
episodes' returns must exceed 150 (a random policy scores about 22).
"""

import numpy as np
import pytest

from rlsweep import make_config
from rlsweep.engine.population import make_population

THRESHOLD = 150.0


def _last20(cfg):
    res = make_population([cfg] * 2, [0, 1]).run()  # one member's program, trained twice
    assert res.complete and not res.diverged.any()
    return res.returns[:, -20:].mean()


@pytest.mark.parametrize(
    "aggregation, lr", [("mean", 0.003181), pytest.param("max", 0.001, marks=pytest.mark.slow)]
)
def test_dqn_learns_cartpole(aggregation, lr):
    cfg = make_config(
        "dqn",
        aggregation=aggregation,
        lr=lr,
        hidden_dim=64,
        batch_size=64,
        epsilon_decay=0.99,
        target_update=10,
        episodes=120,
        eval_episodes=0,
    )
    assert _last20(cfg) > THRESHOLD


def test_reinforce_td0_learns_cartpole():
    cfg = make_config(
        "reinforce",
        baseline="td0",
        hidden_dim=64,
        lr_policy=0.00228,
        lr_value=0.002119,
        episodes=240,
        eval_episodes=0,
    )
    assert _last20(cfg) > THRESHOLD


def test_untrained_policy_is_far_below_threshold():
    # the same measure, with one episode: what the threshold is compared with
    cfg = make_config("reinforce", hidden_dim=64, episodes=20, eval_episodes=0)
    res = make_population([cfg] * 2, [0, 1]).run()  # test_report.py's program
    assert np.mean(res.returns) < 60
