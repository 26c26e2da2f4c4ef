"""Random-search hill climbing on a linear policy: a complete rlsweep algorithm.

rlsweep train --algo-module hill_climb --algo hill-climb --env CartPole-v1
"""

from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp

from rlsweep import Algorithm, BaseConfig, Param, config_field, register


@dataclass(frozen=True)
class HillClimbConfig(BaseConfig):
    algo: ClassVar[str] = "hill-climb"

    noise: float = config_field(
        0.5, "traced", "std of the perturbation of the best weights", low=0.0, low_open=True
    )
    scale: float = config_field(0.1, "traced", "std of the initial weights", low=0.0, low_open=True)

    @property
    def variant(self) -> str:
        return "hill climbing"


class HillClimb(Algorithm):
    """Play each episode with a perturbed copy of the best weights found so far; keep the
    copy when its return is at least the best return."""

    name = "hill-climb"
    config = HillClimbConfig
    metrics = ("charts/best_return",)
    space = (Param("noise", 0.01, 2.0, log=True),)

    def init(self, static, key, hp):
        w = hp["scale"] * jax.random.normal(key, (static.obs_dim, static.n_actions))
        return {
            "params": w,  # the weights this episode plays
            "best": w,  # the best weights so far (what a run saves and evaluates)
            "best_return": jnp.float32(-jnp.inf),
            "ep_return": jnp.float32(0.0),
            "ended": jnp.bool_(False),
        }

    def act(self, static, agent, obs, key, hp):
        return jnp.argmax(obs @ agent["params"]).astype(jnp.int32)

    def observe(self, static, agent, step, hp):
        return {
            **agent,
            "ep_return": agent["ep_return"] + step.reward,
            "ended": step.done > 0,
        }

    def learn_due(self, static, agent, hp):
        return agent["ended"]  # once per episode, at its end

    def learn(self, static, agent, key, hp):
        better = agent["ep_return"] >= agent["best_return"]
        best = jnp.where(better, agent["params"], agent["best"])
        best_return = jnp.maximum(agent["ep_return"], agent["best_return"])
        trial = best + hp["noise"] * jax.random.normal(key, best.shape)
        new = {"params": trial, "best": best, "best_return": best_return,
               "ep_return": jnp.float32(0.0), "ended": jnp.bool_(False)}  # fmt: skip
        return new, {"charts/best_return": best_return}

    def greedy(self, static, params, obs, hp):
        return jnp.argmax(obs @ params, axis=-1).astype(jnp.int32)

    def policy_params(self, agent):
        return agent["best"]


register(HillClimb())
