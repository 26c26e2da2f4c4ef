"""The host engine's step of REINFORCE.

``engine.host.HostPopulation`` knows no algorithm: it steps the Gymnasium environments,
keeps the episode counters and the log, and asks its algorithm's host driver
(``Algorithm.host_driver``) to set up, compile and run each population step. Any
algorithm of the contract, DQN included, gets ``engine.host.LaneHostPopulation``;
REINFORCE, whose fused program runs episode-synchronous rounds, keeps its own step here
(``reinforce``'s TD(0) and policy updates): the TD(0) value update after every step
(vmapped, masked to the members that stepped), and on steps where at least one member's
episode ended (decided in Python, so it costs nothing on the other steps) one vmapped,
masked policy update from the trajectories, padded to ``max_steps`` or to a shorter
bucket that holds the episode (``policy_buckets``; padded steps add exact zeros). Each
member's bucket is its own episode's, so which members finish on the same step does not
change its update.

What a driver keeps beyond the common counters lives in ``state.own`` and is saved in
host checkpoints with the rest.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.algos import reinforce
from rlsweep.algos.common import all_finite, tree_select_members
from rlsweep.engine.host import HostState


def policy_buckets(max_steps: int) -> tuple[int, ...]:
    """Padded lengths of the REINFORCE policy update: 32, 128, 512, ... below ``max_steps``,
    then ``max_steps``. Fewer than the fused engine's (powers of two): on the host each
    bucket is a separate compilation (about a second), and a call costs about the same
    at 32 and 128 steps."""
    out, b = [], 32
    while b < max_steps:
        out.append(b)
        b *= 4
    return tuple(out) + (max_steps,)


class ReinforceHostDriver:
    """Trajectory buffers; TD(0) every step, the policy update at each episode's end."""

    def init(self, pop, state: HostState) -> None:
        m, t, d = pop.padded_size, pop.max_steps, pop.program.static.obs_dim
        state.own = {
            "traj_obs": np.zeros((m, t, d), np.float32),
            "traj_action": np.zeros((m, t), np.int32),
            "traj_reward": np.zeros((m, t), np.float32),
            "v_loss_sum": np.zeros(m, np.float64),
            # with the baseline, the agents at the start of each member's episode (what a
            # member whose update diverges goes back to); without it nothing changes
            # during an episode, so the current agents serve
            "snapshot": jax.tree.map(jnp.copy, state.agents)
            if pop.program.static.baseline
            else None,
        }
        self.buckets = policy_buckets(pop.max_steps)

    def compile(self, pop, state: HostState) -> None:
        m, static = pop.padded_size, pop.program.static
        valid, zeros_f = np.zeros(m, bool), np.zeros(m, np.float32)
        act, td0, _ = _rf_functions(static)
        act_args = (_rf_acting(state.agents), state.obs, state.step_keys, state.total_steps)
        pop._aot("act", act, act_args)
        if static.baseline:
            vstate = _rf_value(state.agents)
            td0_args = (vstate, state.obs, zeros_f, state.obs, zeros_f, valid, pop.hp)
            pop._aot("td0", td0, td0_args)

    def _policy_update(self, pop, n: int, args):
        """The masked policy update on trajectories padded to ``n`` steps (compiled once per
        bucket, on first use; that time counts as compile time)."""
        policy = _rf_functions(pop.program.static)[2]
        pop._aot(("policy", n), policy, args)
        return policy(*args)

    def step(self, pop, state: HostState) -> None:
        static = pop.program.static
        active = pop._active(state)
        actions = np.asarray(
            _rf_functions(static)[0](
                _rf_acting(state.agents), state.obs, state.step_keys, state.total_steps
            )
        )
        next_obs, reward, terminated, ended = pop._step_envs(state, actions, active)
        idx, own = np.flatnonzero(active), state.own
        t = state.ep_length[idx]
        own["traj_obs"][idx, t] = state.obs[idx]
        own["traj_action"][idx, t] = actions[idx]
        own["traj_reward"][idx, t] = reward[idx]
        if static.baseline:  # TD(0) on this single transition, after every step
            stop = ended.astype(np.float32) if static.zero_at_truncation else terminated
            vstate, v_loss = _rf_functions(static)[1](
                _rf_value(state.agents), state.obs, reward, next_obs, stop, active, pop.hp
            )
            state.agents = state.agents.replace(
                value_params=vstate.value_params, value_opt=vstate.value_opt
            )
            own["v_loss_sum"] += np.asarray(v_loss)
        state.steps += 1
        state.total_steps += active
        state.ep_length += active
        state.ep_return += np.where(active, reward, 0.0)
        state.obs = next_obs
        finished = active & ended
        if finished.any():
            self._finish(pop, state, finished)

    def _finish(self, pop, state: HostState, finished: np.ndarray) -> None:
        """The policy updates of the members whose episode ended on this step: one masked
        update per trajectory bucket, each member padded to its own episode's bucket."""
        buckets = np.asarray(self.buckets)
        bucket = buckets[np.searchsorted(buckets, state.ep_length)]
        for n in np.unique(bucket[finished]):
            self._update(pop, state, finished & (bucket == n), int(n))

    def _update(self, pop, state: HostState, finished: np.ndarray, n: int) -> None:
        mask = (np.arange(n)[None, :] < state.ep_length[:, None]) & finished[:, None]
        mask = mask.astype(np.float32)
        own = state.own
        reward = own["traj_reward"][:, :n] * mask
        args = (
            state.agents, own["snapshot"], own["traj_obs"][:, :n], own["traj_action"][:, :n],
            reward, mask, finished, own["v_loss_sum"].astype(np.float32), pop.hp,
        )  # fmt: skip
        state.agents, own["snapshot"], p_loss, diag, ok = self._policy_update(pop, n, args)
        p_loss, ok = np.asarray(p_loss), np.asarray(ok)
        diag = {k: np.asarray(v) for k, v in diag.items()}
        for i in np.flatnonzero(finished):
            if ok[i]:
                e = state.episode[i]
                pop._log(state, i, e)
                state.log_metrics["losses/policy_loss"][i, e] = p_loss[i]
                for k, v in diag.items():
                    state.log_metrics[k][i, e] = v[i]
                if "losses/value_loss" in state.log_metrics:
                    state.log_metrics["losses/value_loss"][i, e] = own["v_loss_sum"][i] / max(
                        state.ep_length[i], 1
                    )
                state.episode[i] += 1
            else:  # diverged: the episode is not logged, the member is frozen
                state.diverged[i] = True
            state.ep_length[i] = 0
            state.ep_return[i] = 0.0
            own["v_loss_sum"][i] = 0.0
            if ok[i] and state.episode[i] < pop.n_episodes:
                pop._reset(state, i)


# ------------------------------------------------------------------------------------------
# The compiled per-step functions, built once per static shape (so populations of the same
# shapes share their compilations). Each is vmapped over the members.
# ------------------------------------------------------------------------------------------


@functools.cache
def _rf_functions(static: reinforce.ReinforceStatic):
    """(act, td0, policy) for REINFORCE."""

    def act_all(agents, obs, step_keys, total_steps):
        def one(agent, o, sk, t):
            k_act, _k_env = jax.random.split(jax.random.fold_in(sk, t))
            return reinforce.act(static, agent, o, k_act)

        return jax.vmap(one)(agents, obs, step_keys, total_steps)

    def td0_all(vstate, obs, reward, next_obs, terminated, valid, hp):
        """``vstate``: the agents with only their value network and its optimiser."""
        # members that did not step keep their value network: the mask is fused into the
        # Adam step (``applied``), not a select over the network afterwards
        new, loss = jax.vmap(
            lambda a, o, r, n, d, h, u: reinforce.td0_update(static, a, o, r, n, d, h, applied=u)
        )(vstate, obs, reward, next_obs, terminated, hp, valid)
        return new, jnp.where(valid, loss, 0.0)

    def policy_all(agents, snapshot, obs, action, reward, mask, finished, v_loss_sum, hp):
        traj = reinforce.Trajectory(obs, action, reward, mask)
        new, p_loss, diag = jax.vmap(lambda a, t, h: reinforce.policy_update(static, a, t, h))(
            agents, traj, hp
        )

        def finite_one(a, loss, v_sum):
            ok = jnp.isfinite(loss) & all_finite(a.policy_params)
            if static.baseline:
                ok &= jnp.isfinite(v_sum) & all_finite(a.value_params)
            return ok

        finite = jax.vmap(finite_one)(new, p_loss, v_loss_sum)
        ok = finished & finite
        # A member whose update is not finite goes back to its state from before the
        # episode (as the fused engine does) and is frozen by the host. Without a baseline
        # nothing changed during the episode, so that state is the current one
        # (``snapshot`` is None).
        if snapshot is not None:
            agents = tree_select_members(finished & ~finite, snapshot, agents)
        agents = tree_select_members(ok, new, agents)
        if snapshot is not None:
            snapshot = tree_select_members(ok, agents, snapshot)
        return agents, snapshot, p_loss, diag, ok

    return (
        jax.jit(act_all),
        jax.jit(td0_all, donate_argnums=(0,)),
        jax.jit(policy_all, donate_argnums=(0, 1)),
    )


def _rf_acting(agents: reinforce.ReinforceState) -> reinforce.ReinforceState:
    """What ``reinforce.act`` reads: the policy parameters."""
    return agents.replace(policy_opt=None, value_params=None, value_opt=None)


def _rf_value(agents: reinforce.ReinforceState) -> reinforce.ReinforceState:
    """What ``reinforce.td0_update`` reads and writes: the value network and its Adam."""
    return agents.replace(policy_params=None, policy_opt=None)
