"""Rule-by-rule checks of Monte-Carlo REINFORCE and its TD(0) baseline."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlsweep import make_config
from rlsweep.algos import reinforce
from rlsweep.engine.population import Population, make_population

CFG = make_config("reinforce", hidden_dim=16, baseline="td0", grad_var_every=0)
STATIC = CFG.algorithm.static(CFG, obs_dim=3, n_actions=2)


def _hp(lr_policy, lr_value, gamma):
    return dict(lr_policy=jnp.float32(lr_policy), lr_value=jnp.float32(lr_value),
                gamma=jnp.float32(gamma))  # fmt: skip


def test_returns_computed_backwards_match_numpy_loop():
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=12).astype(np.float32)
    mask = np.ones(12, np.float32)
    mask[9:] = 0  # a 9-step episode padded to 12
    got = np.asarray(reinforce.discounted_returns(jnp.asarray(rewards * mask), 0.95))
    expected, g = [], 0.0
    for r in reversed(rewards[:9].tolist()):
        g = r + 0.95 * g
        expected.insert(0, g)
    np.testing.assert_allclose(got[:9], expected, rtol=1e-5)


def test_standardise_uses_unbiased_std_and_skips_single_step():
    adv = np.array([1.0, 2.0, 4.0, 7.0, 0.0, 0.0], np.float32)
    mask = np.array([1, 1, 1, 1, 0, 0], np.float32)
    got = np.asarray(reinforce.standardise(jnp.asarray(adv), jnp.asarray(mask)))
    a = adv[:4]
    np.testing.assert_allclose(got[:4], (a - a.mean()) / (a.std(ddof=1) + 1e-8), rtol=1e-5)
    assert np.all(got[4:] == 0)
    one = np.asarray(reinforce.standardise(jnp.array([3.0, 0.0]), jnp.array([1.0, 0.0])))
    np.testing.assert_allclose(one, [3.0, 0.0])  # one step: left as it is


def _traj(key, T=6, n=4):
    k1, k2, k3 = jax.random.split(key, 3)
    mask = (jnp.arange(T) < n).astype(jnp.float32)
    return reinforce.Trajectory(
        jax.random.normal(k1, (T, 3)),
        jax.random.randint(k2, (T,), 0, 2),
        jax.random.normal(k3, (T,)) * mask,
        mask,
    )


def test_policy_loss_and_advantage_with_fixed_baseline():
    state = reinforce.init(jax.random.PRNGKey(0), STATIC)
    traj = _traj(jax.random.PRNGKey(1))
    adv, returns = reinforce.advantages(STATIC, state, traj, 0.9)
    n = 4
    obs, act, rew = (np.asarray(x)[:n] for x in (traj.obs, traj.action, traj.reward))
    g = np.zeros(n)
    acc = 0.0
    for t in reversed(range(n)):
        acc = rew[t] + 0.9 * acc
        g[t] = acc
    v = np.asarray(reinforce._value(STATIC).apply(state.value_params, obs))[:, 0]
    a = g - v
    a = (a - a.mean()) / (a.std(ddof=1) + 1e-8)
    np.testing.assert_allclose(np.asarray(adv)[:n], a, rtol=1e-4, atol=1e-5)
    logits = np.asarray(reinforce._policy(STATIC).apply(state.policy_params, obs))
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    loss = -(logp[np.arange(n), act] * a).sum()
    got = reinforce.policy_loss(STATIC, state.policy_params, traj, adv)
    np.testing.assert_allclose(float(got), loss, rtol=1e-4)
    # the diagnostics: advantages before standardisation, entropy, V(s_0), gradient norm
    hp = _hp(1e-2, 1e-2, 0.9)
    _, _, diag = reinforce.policy_update(STATIC, state, traj, hp)
    np.testing.assert_allclose(float(diag["diagnostics/adv_mean"]), (g - v).mean(), rtol=1e-5)
    np.testing.assert_allclose(float(diag["diagnostics/adv_std"]), (g - v).std(ddof=1), rtol=1e-5)
    np.testing.assert_allclose(float(diag["diagnostics/v_start"]), v[0], rtol=1e-6)
    p = np.exp(logp)
    np.testing.assert_allclose(
        float(diag["diagnostics/entropy"]), -(p * logp).sum(1).mean(), rtol=1e-5
    )
    grads = jax.grad(reinforce.policy_loss, argnums=1)(STATIC, state.policy_params, traj, adv)
    norm = np.sqrt(sum(float(jnp.sum(x * x)) for x in jax.tree.leaves(grads)))
    np.testing.assert_allclose(float(diag["diagnostics/grad_norm"]), norm, rtol=1e-5)
    # V is held fixed: the policy gradient does not reach the value network.
    hp = _hp(1e-2, 1e-2, 0.9)
    new, _, diag = reinforce.policy_update(STATIC, state, traj, hp)
    assert all(
        jax.tree.leaves(
            jax.tree.map(
                lambda x, y: bool(jnp.array_equal(x, y)), new.value_params, state.value_params
            )
        )
    )


def test_td0_target_and_truncation_bootstrap():
    state = reinforce.init(jax.random.PRNGKey(0), STATIC)
    hp = _hp(1e-2, 1e-2, 0.9)
    s, s2 = jnp.ones(3), -jnp.ones(3)
    v = lambda p, x: float(reinforce._value(STATIC).apply(p, x[None])[0, 0])  # noqa: E731
    for terminated, target in [(0.0, 0.5 + 0.9 * v(state.value_params, s2)), (1.0, 0.5)]:
        _, loss = reinforce.td0_update(
            STATIC, state, s, jnp.float32(0.5), s2, jnp.float32(terminated), hp
        )
        np.testing.assert_allclose(float(loss), (v(state.value_params, s) - target) ** 2, rtol=1e-5)


def _run(env, baseline, episodes, seeds=(0, 1), **kw):
    cfg = make_config(
        "reinforce",
        env=env,
        baseline=baseline,
        hidden_dim=16,
        episodes=episodes,
        seeds=len(seeds),
        eval_episodes=0,
        **kw,
    )
    carries = []
    for seed in seeds:  # one member's program (the engine's CPU layout), trained per seed
        pop = Population([cfg], [seed])
        carry = pop.init()
        while bool(jnp.any(jax.vmap(pop.program.active)(carry))):
            carry = pop.advance(carry, 50)
        carries.append(carry)
    return pop, jax.tree.map(lambda *x: jnp.concatenate(x), *carries)


def test_value_updated_every_step_policy_once_per_episode():
    pop, carry = _run("CartPole-v1", "td0", episodes=7, max_steps=30)
    steps = np.asarray(carry.total_steps)
    assert np.all(np.asarray(carry.episode) == 7)
    # Adam's step counters: one value step per environment step, one policy step per episode
    learner = carry.agent.learner  # the generic cycle's reinforce.Agent (a CPU)
    np.testing.assert_array_equal(np.asarray(learner.value_opt.count), steps)
    np.testing.assert_array_equal(np.asarray(learner.policy_opt.count), [7, 7])
    lengths = np.asarray(carry.log.length)
    np.testing.assert_array_equal(lengths.sum(1), steps)
    assert lengths.max() <= 30


@pytest.mark.parametrize("baseline", [pytest.param("none", marks=pytest.mark.slow), "td0"])
def test_probe_prefers_rewarded_action(baseline):
    pop, carry = _run(  # no gradient-variance probe: the test reads none
        "probe/ActionReward-v0", baseline, episodes=300, lr_policy=1e-2, lr_value=1e-2,
        grad_var_every=0,
    )  # fmt: skip
    logits = jax.vmap(lambda p: reinforce._policy(pop.program.static).apply(p, jnp.zeros((1, 1))))(
        carry.agent.learner.policy_params
    )
    p_rewarded = np.asarray(jax.nn.softmax(logits, -1))[:, 0, 1]
    assert np.all(p_rewarded > 0.9), p_rewarded
    if baseline == "td0":  # V(0) -> E[r] under the (mostly rewarded) policy, between 0 and 1
        v = jax.vmap(lambda p: reinforce._value(pop.program.static).apply(p, jnp.zeros((1, 1))))(
            carry.agent.learner.value_params
        )
        assert np.all((np.asarray(v) > 0.5) & (np.asarray(v) < 1.05))


def test_probe_two_step_value_learns_discounting():
    pop, carry = _run(  # no gradient-variance probe: the test reads none
        "probe/TwoStepDiscount-v0", "td0", episodes=400, lr_value=1e-2, gamma=0.9, grad_var_every=0
    )
    v = jax.vmap(
        lambda p: reinforce._value(pop.program.static).apply(p, jnp.array([[0.0], [1.0]]))
    )(carry.agent.learner.value_params)
    np.testing.assert_allclose(np.asarray(v)[:, :, 0], [[0.9, 1.0]] * 2, atol=0.05)


@pytest.mark.parametrize("unroll", ["1", "0"])
def test_engine_runs_episodes_as_the_plain_loop_of_the_algorithm_functions(unroll, engine):
    """Both fused programs of REINFORCE against the textbook loop of each member alone,
    written here from the algorithm's functions: reset, then act, step, record, TD(0) on
    the transition until the episode ends, then one policy update on the whole
    trajectory. ``unroll`` "1": the generic cycle, members written out one by one
    (a CPU's); "0": vmapped members (a GPU's), which learn together (a member whose
    episode has ended waits for the others, then one batched update). Members
    with different hyperparameters, whose episodes end at different steps; the same
    returns and lengths, the same parameters."""
    engine(unroll=unroll == "1")
    from rlsweep.engine.population import member_key
    from rlsweep.engine.programs import _keys

    T, E = 40, 6
    cfgs = [
        make_config(
            "reinforce",
            baseline="td0",
            hidden_dim=16,
            episodes=E,
            max_steps=T,
            eval_episodes=0,
            lr_policy=lr_p,
            lr_value=lr_v,
            gamma=g,
        )
        for lr_p, lr_v, g in [(1e-2, 1e-2, 0.99), (3e-3, 1e-3, 0.9), (2e-2, 5e-3, 0.95)]
    ]
    seeds = [0, 4, 7]
    pop = Population(cfgs, seeds)
    carry = pop.advance(pop.init(), 10**6)
    static, env = pop.program.static, pop.program.env
    assert pop.program.waits(3) == (unroll == "0")
    assert np.all(np.asarray(carry.episode) == E)

    act = jax.jit(lambda a, o, k: reinforce.act(static, a, o, k))
    td0 = jax.jit(lambda a, o, r, n, d, h: reinforce.td0_update(static, a, o, r, n, d, h))
    update = jax.jit(lambda a, t, h: reinforce.policy_update(static, a, t, h))
    step, reset = jax.jit(env.step), jax.jit(env.reset)
    for i, seed in enumerate(seeds):
        hp = jax.tree.map(lambda x, i=i: x[i], pop.hp)
        k_params, k_step, k_reset = _keys(member_key(seed))
        agent, total, returns, lengths = reinforce.init(k_params, static), 0, [], []
        for e in range(E):
            obs, env_state = reset(jax.random.fold_in(k_reset, e))
            rows = []
            for _ in range(T):
                k_act, k_env = jax.random.split(jax.random.fold_in(k_step, total))
                action = act(agent, obs, k_act)
                next_obs, env_state, reward, terminated = step(k_env, env_state, action)
                rows.append((obs, action, reward))
                agent, _ = td0(agent, obs, reward, next_obs, terminated.astype(jnp.float32), hp)
                total += 1
                if bool(terminated):
                    break
                obs = next_obs
            n = len(rows)
            pad = [(np.zeros(static.obs_dim, np.float32), 0, 0.0)] * (T - n)
            o, a, r = (np.asarray(x) for x in zip(*(rows + pad)))
            mask = (np.arange(T) < n).astype(np.float32)
            traj = reinforce.Trajectory(
                jnp.asarray(o, jnp.float32), jnp.asarray(a, jnp.int32), jnp.asarray(r), mask
            )
            agent, _, _ = update(agent, traj, hp)
            returns.append(float(sum(x[2] for x in rows)))
            lengths.append(n)

        np.testing.assert_array_equal(np.asarray(carry.log.length[i, :E]), lengths)
        np.testing.assert_array_equal(np.asarray(carry.log.ret[i, :E]), returns)
        assert int(carry.total_steps[i]) == total
        got = jax.tree.map(lambda x, i=i: np.asarray(x[i]), carry.agent.learner)
        for g_leaf, r_leaf in zip(jax.tree.leaves(got), jax.tree.leaves(agent)):
            np.testing.assert_allclose(g_leaf, np.asarray(r_leaf), rtol=1e-5, atol=1e-6)
    lengths = np.asarray(carry.log.length)[:, :E]
    assert len(set(lengths[:, 0])) > 1 or len(set(lengths[:, 1])) > 1  # ends differ in a round


def test_observe_with_a_mask_leaves_a_member_that_did_not_step_alone():
    """``reinforce.observe`` with ``Step.valid`` (``masks_observe``): False leaves the agent
    as it was, leaf for leaf (the TD(0) Adam step and the trajectory row take the mask);
    True computes what the unmasked observe computes."""

    from rlsweep.algos.base import Step

    static = CFG.algorithm.static(CFG.replace(max_steps=8), obs_dim=3, n_actions=2)
    hp = _hp(1e-2, 1e-2, 0.9)
    agent = reinforce.agent_init(static, jax.random.PRNGKey(0))
    step = Step(jnp.ones(3), jnp.int32(1), jnp.float32(1.0), jnp.full(3, 0.5),
                jnp.float32(0.0), jnp.float32(1.0))  # fmt: skip
    agent = reinforce.observe(static, agent, step, hp)  # one step in, so t and v move
    plain = reinforce.observe(static, agent, step, hp)
    masked = jax.jit(lambda a, s: reinforce.observe(static, a, s, hp))
    kept = masked(agent, step._replace(valid=jnp.bool_(False)))
    stepped = masked(agent, step._replace(valid=jnp.bool_(True)))
    for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(agent)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(stepped), jax.tree.leaves(plain)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    assert int(stepped.t) == 2 and bool(stepped.ended) and int(kept.t) == 1
    moved = [not np.array_equal(x, y) for x, y in zip(
        jax.tree.leaves(stepped.learner.value_params), jax.tree.leaves(agent.learner.value_params))]  # fmt: skip
    assert any(moved)  # the TD(0) step was taken


def test_gradient_variances_hand_computed():
    """The variance of the per-episode gradient estimate, with and without the baseline,
    standardised (as training) and raw, and the raw signal-to-noise ratio, against the
    same computed one episode at a time in NumPy terms."""
    state = reinforce.init(jax.random.PRNGKey(0), STATIC)
    trajs = jax.tree.map(
        lambda *xs: jnp.stack(xs), *[_traj(jax.random.PRNGKey(k)) for k in range(4)]
    )
    got = reinforce.gradient_variances(STATIC, state, trajs, 0.9)
    assert set(got) == set(reinforce.GRAD_VAR_METRICS)

    def grad(traj, baseline, standardised):
        g = np.asarray(reinforce.discounted_returns(traj.reward * traj.mask, 0.9))
        if baseline:
            g = g - np.asarray(reinforce.value(STATIC, state.value_params, traj.obs))
        g = jnp.asarray(g) * traj.mask
        adv = reinforce.standardise(g, traj.mask) if standardised else g
        gr = jax.grad(reinforce.policy_loss, argnums=1)(STATIC, state.policy_params, traj, adv)
        return np.concatenate([np.asarray(x).ravel() for x in jax.tree.leaves(gr)])

    def estimates(baseline, standardised):
        return np.stack([
            grad(jax.tree.map(lambda x, k=k: x[k], trajs), baseline, standardised)
            for k in range(4)
        ])  # fmt: skip

    for baseline, tag in ((True, "baseline"), (False, "no_baseline")):
        g = estimates(baseline, True)
        np.testing.assert_allclose(
            float(got[f"diagnostics/grad_var_{tag}"]), g.var(axis=0, ddof=1).sum(), rtol=1e-4
        )
        g = estimates(baseline, False)
        var = g.var(axis=0, ddof=1).sum()
        np.testing.assert_allclose(float(got[f"diagnostics/grad_var_raw_{tag}"]), var, rtol=1e-4)
        snr = (g.mean(axis=0) ** 2).sum() / var
        np.testing.assert_allclose(float(got[f"diagnostics/grad_snr_raw_{tag}"]), snr, rtol=1e-4)
    assert float(got["diagnostics/grad_var_baseline"]) != float(
        got["diagnostics/grad_var_no_baseline"]
    )
    # standardising changes the estimate: the raw and standardised variances differ
    assert float(got["diagnostics/grad_var_raw_no_baseline"]) != pytest.approx(
        float(got["diagnostics/grad_var_no_baseline"]), rel=1e-3
    )


@pytest.mark.slow  # about 50 s
def test_gradient_variance_probe_changes_no_training_result():
    """The probe rolls out on its own random stream: returns, lengths and parameters are
    bit-identical with and without it, and it writes both variances every k-th episode."""
    cfg = make_config(
        "reinforce", baseline="td0", hidden_dim=16, episodes=12, eval_episodes=0,
        grad_var_every=4, grad_var_episodes=3,
    )  # fmt: skip
    off = Population([cfg.replace(grad_var_every=0)] * 2, [0, 1]).run()
    on = Population([cfg] * 2, [0, 1]).run()
    np.testing.assert_array_equal(on.returns, off.returns)
    np.testing.assert_array_equal(on.lengths, off.lengths)
    for a, b in zip(jax.tree.leaves(on.params), jax.tree.leaves(off.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in reinforce.GRAD_VAR_METRICS:
        v = on.metrics[k]
        measured = np.isfinite(v)
        assert measured[:, [3, 7, 11]].all() and measured.sum() == 6, v
        assert (v[measured] > 0).all()
    assert "diagnostics/grad_var_baseline" not in off.metrics
    # a run shorter than the probe's period: its program has no probe, its columns are NaN
    short = Population([cfg.replace(grad_var_every=13)] * 2, [0, 1]).run()
    np.testing.assert_array_equal(short.returns, off.returns)
    for a, b in zip(jax.tree.leaves(short.params), jax.tree.leaves(off.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in reinforce.GRAD_VAR_METRICS:
        assert short.metrics[k].shape == on.metrics[k].shape and np.isnan(short.metrics[k]).all()


def test_a_run_shorter_than_the_probes_period_compiles_no_probe():
    """The probe falls due at a member's every ``grad_var_every``-th episode: a run of
    fewer episodes never reaches one, so its program leaves the probe out (a fifth fewer
    kernels to compile), and keeps the probe's columns, which stay NaN (the slow
    ``test_gradient_variance_probe_changes_no_training_result`` trains it)."""
    cfg = make_config("reinforce", baseline="td0", hidden_dim=16, episodes=12, eval_episodes=0,
                      grad_var_every=12, grad_var_episodes=3)  # fmt: skip

    def lowered(c):
        pop = Population([c], [0])
        spec = pop.carry_spec()
        text = jax.jit(pop.program.chunk).lower(spec, pop.hp, 1, 0).as_text()
        return spec, text.count("stablehlo.while")

    (due_spec, due_loops), (short_spec, short_loops) = (
        lowered(cfg),
        lowered(cfg.replace(grad_var_every=13)),
    )
    assert short_loops < due_loops  # the probe's rollout loop is gone
    for k in reinforce.GRAD_VAR_METRICS:  # its columns are kept
        assert short_spec.log.metrics[k].shape == due_spec.log.metrics[k].shape == (1, 64)


@pytest.mark.parametrize("backend", ["fused", pytest.param("host", marks=pytest.mark.slow)])
def test_td0_truncation_zero_stops_the_bootstrap_at_the_time_limit(backend):
    """``td0_truncation = "zero"`` (the seed listing's TD(0) target): on a task that is
    never terminated, only truncated, the value of the last state before the limit is
    fitted to r alone, not r + gamma V(s_T). With the default it bootstraps."""
    from rlsweep import make_config as mk
    from rlsweep.engine.population import program_for
    from rlsweep.envs import make_jax_env

    env = make_jax_env("CartPole-v1")
    vals = {}
    for mode in ("bootstrap", "zero"):
        cfg = mk("reinforce", baseline="td0", hidden_dim=16, max_steps=5, episodes=1,
                 td0_truncation=mode)  # fmt: skip
        prog = program_for(cfg, env, env)
        assert (prog.static.td0_truncation == "zero") == (mode == "zero")
        vals[mode] = prog
    # the engines pass "terminated" at the limit: check the TD target it implies
    state = reinforce.init(jax.random.PRNGKey(0), vals["zero"].static)
    hp = _hp(1e-3, 0.5, 0.9)
    obs, nxt = jnp.ones(4) * 0.1, jnp.ones(4) * 0.2
    v_next = float(reinforce.value(vals["zero"].static, state.value_params, nxt))
    v_now = float(reinforce.value(vals["zero"].static, state.value_params, obs))
    _, loss_zero = reinforce.td0_update(vals["zero"].static, state, obs, 1.0, nxt, 1.0, hp)
    _, loss_boot = reinforce.td0_update(vals["zero"].static, state, obs, 1.0, nxt, 0.0, hp)
    np.testing.assert_allclose(float(loss_zero), (v_now - 1.0) ** 2, rtol=1e-5)
    np.testing.assert_allclose(float(loss_boot), (v_now - 1.0 - 0.9 * v_next) ** 2, rtol=1e-5)
    # and both engines train with it: the value losses of the two modes differ
    runs = {}
    for mode in ("bootstrap", "zero"):
        cfg = mk("reinforce", baseline="td0", hidden_dim=16, max_steps=8, episodes=6,
                 eval_episodes=0, td0_truncation=mode, backend=backend, lr_value=0.05)  # fmt: skip
        if backend == "host":
            from rlsweep.engine.host import HostPopulation

            runs[mode] = HostPopulation([cfg], [0]).run()
        else:
            runs[mode] = Population([cfg], [0]).run()
    a, b = (runs[m].metrics["losses/value_loss"] for m in ("bootstrap", "zero"))
    # the same episodes (the value network does not act), different value targets
    np.testing.assert_array_equal(runs["bootstrap"].lengths, runs["zero"].lengths)
    assert not np.array_equal(a, b)


def _learned_apart_and_together(cfgs, seeds, engine):
    """The same members each in a program of its own (the engine's CPU layout: each
    member's update on its own episode) and vmapped in one program (members that learn
    together, ``StepProgram.waits``)."""
    apart = make_population(cfgs, seeds)
    assert not any(p.program.waits(p.padded_size) for p in apart.parts)
    apart = apart.run(chunk_seconds=0.2)
    engine(unroll=False)
    pop = Population(cfgs, seeds)
    assert pop.program.waits(len(seeds))
    return apart, pop.run(chunk_seconds=0.2)


def test_members_that_learn_together_log_what_members_learning_apart_log(engine):
    """Vmapped, a REINFORCE member whose episode has ended waits, without stepping, until
    every active member's has, and then they all make their policy updates in one batch
    (``EngineHints.learns_together``). It plays the same episodes as a member in a program
    of its own; each update's metrics land on the episode it learned from, the
    gradient-variance probe measures the updated policy at the same episodes, the last
    episode's update is made, and a member whose update diverges is frozen with the same
    record. Where they differ is rounding: a batched update pads every episode to the
    round's longest."""
    cfg = make_config(
        "reinforce", baseline="td0", hidden_dim=16, episodes=40, eval_episodes=0,
        grad_var_every=10, grad_var_episodes=3, lr_policy=5e-3, lr_value=5e-3,
    )  # fmt: skip
    cfgs = [cfg, cfg, cfg.replace(lr_policy=2e-2), cfg.replace(lr_policy=1e30)]
    apart, together = _learned_apart_and_together(cfgs, [0, 1, 2, 0], engine)
    assert together.diverged.tolist() == apart.diverged.tolist() == [False] * 3 + [True]
    assert (together.episodes_done[:3] == 40).all() and together.episodes_done[3] < 40
    np.testing.assert_array_equal(together.episodes_done, apart.episodes_done)
    np.testing.assert_array_equal(together.total_steps, apart.total_steps)
    np.testing.assert_array_equal(together.returns, apart.returns)
    np.testing.assert_array_equal(together.lengths, apart.lengths)
    assert sorted(together.metrics) == sorted(apart.metrics)
    for k, got in together.metrics.items():
        want = apart.metrics[k][:3]
        np.testing.assert_array_equal(np.isnan(got[:3]), np.isnan(want), err_msg=k)
        scale = np.nanmax(np.abs(want))
        np.testing.assert_allclose(got[:3], want, rtol=1e-4, atol=1e-4 * scale, err_msg=k)
    assert np.isfinite(together.metrics[reinforce.GRAD_VAR_METRICS[0]]).sum() == 3 * 4
    assert not np.isnan(together.metrics["losses/policy_loss"][:3]).any()  # the last one too
    for a, b in zip(jax.tree.leaves(together.params), jax.tree.leaves(apart.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_a_chunk_of_members_that_learn_together_ends_with_none_waiting(engine):
    """Chunks of a few steps each: every chunk ends with no member waiting for its update
    (so a chunk's end is a point where members can be moved between programs, saved or
    stopped), and the run is the one-chunk run bit for bit."""
    engine(unroll=False)
    cfg = make_config("reinforce", baseline="none", hidden_dim=16, episodes=12, eval_episodes=0)
    cfgs, seeds = [cfg, cfg.replace(lr_policy=3e-2), cfg], [0, 1, 5]
    whole = Population(cfgs, seeds)
    one = whole.advance(whole.init(), 10**6)
    pop = Population(cfgs, seeds)
    carry, chunks = pop.init(), 0
    due = jax.jit(jax.vmap(lambda a: pop.program.algorithm.learn_due(pop.program.static, a, None)))
    while pop.active(carry):
        carry = pop.advance(carry, 7)
        chunks += 1
        assert not np.asarray(due(carry.agent)).any()
    assert chunks >= 6  # a chunk ends between rounds (of an episode per member)
    for a, b in zip(jax.tree.leaves(carry), jax.tree.leaves(one)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
