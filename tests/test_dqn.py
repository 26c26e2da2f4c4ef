"""Rule-by-rule checks of Dueling DQN and probe environments."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlsweep import make_config
from rlsweep.algos import dqn
from rlsweep.engine.population import Population, make_population

CFG = make_config("dqn", hidden_dim=16, batch_size=5, buffer_size=20)
STATIC = CFG.algorithm.static(CFG, obs_dim=3, n_actions=2)


def _hp(**kw):
    base = dict(
        lr=1e-2,
        gamma=0.9,
        epsilon_start=1.0,
        epsilon_min=0.3,
        epsilon_decay=0.8,
        target_update=3,
        train_freq=1,
        aggregation=0,
        double=0,
    )
    base.update(kw)
    ints = ("target_update", "train_freq", "aggregation", "double")
    return {k: jnp.asarray(v, jnp.int32 if k in ints else jnp.float32) for k, v in base.items()}


def _batch(key, obs_dim=3):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return dqn.Transition(
        jax.random.normal(k1, (5, obs_dim)),
        jax.random.randint(k2, (5,), 0, 2),
        jax.random.normal(k3, (5,)),
        jax.random.normal(k4, (5, obs_dim)),
        jnp.array([0.0, 1.0, 0.0, 0.0, 1.0]),
    )


@pytest.mark.parametrize("aggregation", ["mean", "max"])
def test_td_loss_matches_hand_computation(aggregation):
    code = ["mean", "max"].index(aggregation)
    hp = _hp(aggregation=code)
    state = dqn.init(jax.random.PRNGKey(0), STATIC, hp)
    target_params = jax.tree.map(lambda x: x * 1.3, state.params)  # a different target net
    b = _batch(jax.random.PRNGKey(1))
    # the target network uses the same aggregation as the online one
    q = np.asarray(dqn.network(STATIC).apply(state.params, b.obs, aggregation))
    q_next = np.asarray(dqn.network(STATIC).apply(target_params, b.next_obs, aggregation))
    target = np.asarray(b.reward) + 0.9 * (1 - np.asarray(b.terminated)) * q_next.max(1)
    expected = np.mean((q[np.arange(5), np.asarray(b.action)] - target) ** 2)
    got = dqn.td_loss(STATIC, state.params, target_params, b, jnp.float32(0.9), jnp.int32(code))
    np.testing.assert_allclose(float(got), expected, rtol=1e-5)


@pytest.mark.parametrize("aggregation", ["mean", "max"])
def test_double_dqn_target_is_the_target_net_at_the_online_argmax(aggregation):
    """Double DQN (``double = true``): y = r + gamma (1 - d) Q_target(s', argmax Q_online(s'))."""
    code = ["mean", "max"].index(aggregation)
    state = dqn.init(jax.random.PRNGKey(0), STATIC, _hp(aggregation=code))
    target_params = jax.tree.map(lambda x: -0.7 * x, state.params)  # they disagree on a'
    b = _batch(jax.random.PRNGKey(1))
    q_online = np.asarray(dqn.network(STATIC).apply(state.params, b.next_obs, aggregation))
    q_target = np.asarray(dqn.network(STATIC).apply(target_params, b.next_obs, aggregation))
    assert (q_online.argmax(1) != q_target.argmax(1)).any()  # the two targets differ here
    not_done = 0.9 * (1 - np.asarray(b.terminated))
    double = q_target[np.arange(5), q_online.argmax(1)]
    for flag, q_next in ((1, double), (0, q_target.max(1))):
        got = dqn.td_target(
            STATIC, target_params, b, jnp.float32(0.9), jnp.int32(code), jnp.int32(flag),
            state.params,
        )  # fmt: skip
        np.testing.assert_allclose(np.asarray(got), np.asarray(b.reward) + not_done * q_next, 1e-5)
    # the update uses it: the loss of a double member is the TD error against that target
    q = np.asarray(dqn.network(STATIC).apply(state.params, b.obs, aggregation))
    y = np.asarray(b.reward) + not_done * double
    loss, _ = dqn.loss_and_grads(
        STATIC, state.replace(target_params=target_params), b, _hp(aggregation=code, double=1)
    )
    np.testing.assert_allclose(float(loss), np.mean((q[np.arange(5), b.action] - y) ** 2), 1e-5)


@pytest.mark.slow  # about 30 s; the Double DQN target is pinned by its unit test
def test_plain_and_double_dqn_train_in_one_program_each_as_alone(engine):
    """A traced flag: one compiled program holds both; on a CPU each member computes exactly
    what it computes alone, and the double member learns otherwise than the plain one."""
    import tomllib

    from rlsweep import from_dict
    from rlsweep.experiment import group_by_program

    engine(shards=1)
    plain = make_config(
        "dqn",
        hidden_dim=16,
        batch_size=8,
        buffer_size=500,
        episodes=12,
        seeds=1,
        eval_episodes=0,
        lr=1e-2,
        target_update=50,
        epsilon_decay=0.95,
    )  # fmt: skip (a target that lags: the two networks' argmax over s' differ)
    double = plain.replace(double=True)
    assert group_by_program([plain, double]) == [[0, 1]]  # one program
    assert "double" not in plain.to_dict() and double.to_dict()["double"] is True
    assert from_dict(tomllib.loads(double.to_toml())) == double
    both = Population([plain, double], [0, 0]).run()
    alone = [Population([c], [0]).run() for c in (plain, double)]
    for i, ref in enumerate(alone):
        np.testing.assert_array_equal(both.returns[i], ref.returns[0])
        for x, y in zip(jax.tree.leaves(both.params), jax.tree.leaves(ref.params)):
            np.testing.assert_array_equal(np.asarray(x)[i], np.asarray(y)[0])
    # same seed, same start; the targets differ, so the networks learn apart
    w = [np.asarray(x) for x in jax.tree.leaves(both.params)]
    assert not all(np.array_equal(x[0], x[1]) for x in w)
    assert not np.array_equal(both.returns[0], both.returns[1])


def test_epsilon_decays_per_update_and_target_copies_every_k_updates():
    hp = _hp()
    state = dqn.init(jax.random.PRNGKey(0), STATIC, hp)
    update = jax.jit(lambda s, b: dqn.update(STATIC, s, b, hp))
    eps, history = 1.0, []
    for i in range(1, 8):
        prev_params = state.params
        state, _, applied = update(state, _batch(jax.random.PRNGKey(i)))
        assert bool(applied)
        eps = max(eps * 0.8, 0.3)  # multiplied after every update, floored at epsilon_min
        np.testing.assert_allclose(float(state.epsilon), eps, rtol=1e-6)
        same_as_online = all(
            jax.tree.leaves(
                jax.tree.map(
                    lambda a, b: bool(jnp.array_equal(a, b)), state.target_params, state.params
                )
            )
        )
        history.append(same_as_online)
        assert int(state.n_updates) == i
        assert not all(
            jax.tree.leaves(
                jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), prev_params, state.params)
            )
        )
    # hard copy after updates 3 and 6 only (target_update = 3)
    assert history == [False, False, True, False, False, True, False]
    assert float(state.epsilon) == pytest.approx(0.3)


def _population(env, **kw):
    cfg = make_config("dqn", env=env, hidden_dim=16, seeds=1, eval_episodes=0, **kw)
    pop = Population([cfg], [0])
    return pop, pop.init()


def test_first_update_once_buffer_holds_batch_size():
    pop, carry = _population(
        "probe/Counter-v0", batch_size=8, buffer_size=50, max_steps=5, episodes=100
    )
    seen = []
    for _ in range(12):
        carry = pop.advance(carry, 1)
        seen.append(
            (
                int(carry.total_steps[0]),
                int(carry.agent.dqn.n_updates[0]),
                int(carry.agent.replay.size[0]),
            )
        )
    for steps, n_updates, size in seen:
        assert size == steps
        assert n_updates == max(0, steps - 8 + 1)  # first update at the 8th transition


def test_train_freq_gates_updates():
    pop, carry = _population(
        "probe/Counter-v0", batch_size=4, buffer_size=50, max_steps=5, episodes=100, train_freq=3
    )
    carry = pop.advance(carry, 30)
    # updates at steps 6, 9, ..., 30 (multiples of 3 once the buffer holds 4)
    assert int(carry.agent.dqn.n_updates[0]) == len([t for t in range(4, 31) if t % 3 == 0])


def test_truncation_stores_true_final_observation_and_is_not_terminal():
    pop, carry = _population(
        "probe/Counter-v0", batch_size=4, buffer_size=50, max_steps=5, episodes=100
    )
    carry = pop.advance(carry, 12)
    data = jax.device_get(carry.agent.replay.data)
    obs, nxt, term = data.obs[0, :12, 0], data.next_obs[0, :12, 0], data.terminated[0, :12]
    # Counter observations are the step index: episodes of 5 steps, truncated.
    np.testing.assert_array_equal(obs, [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1])
    np.testing.assert_array_equal(nxt, [1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 1, 2])  # 5, not 0
    np.testing.assert_array_equal(term, np.zeros(12))  # truncation is not termination
    assert int(carry.episode[0]) == 2
    np.testing.assert_array_equal(np.asarray(carry.log.length[0, :2]), [5, 5])
    np.testing.assert_array_equal(np.asarray(carry.log.end_step[0, :2]), [5, 10])


def test_termination_is_stored():
    pop, carry = _population("probe/OneStepConstant-v0", batch_size=4, buffer_size=50, episodes=100)
    carry = pop.advance(carry, 6)
    assert np.all(np.asarray(carry.agent.replay.data.terminated[0, :6]) == 1.0)
    assert int(carry.episode[0]) == 6


def _train_probe(env, aggregation="mean", episodes=600, **kw):
    cfg = make_config(
        "dqn",
        env=env,
        aggregation=aggregation,
        hidden_dim=32,
        batch_size=32,
        buffer_size=1000,
        lr=3e-3,
        epsilon_decay=0.99,
        target_update=10,
        episodes=episodes,
        seeds=2,
        eval_episodes=0,
        gamma=0.9,
        **kw,
    )
    pop = make_population([cfg] * 2, [0, 1])  # one member's program, trained twice
    res = pop.run()
    net = dqn.network(pop.program.static)
    return lambda obs: np.asarray(
        jax.vmap(lambda p: net.apply(p, jnp.asarray(obs, jnp.float32), aggregation))(res.params)
    )


def test_probe_one_step_constant_reward():
    q = _train_probe("probe/OneStepConstant-v0")([[0.0]])
    np.testing.assert_allclose(q, 1.0, atol=0.05)  # Q(s, a) = r = 1


def test_probe_two_step_discounting():
    q = _train_probe("probe/TwoStepDiscount-v0", episodes=800)([[0.0], [1.0]])
    np.testing.assert_allclose(q[:, 0], 0.9, atol=0.05)  # Q(0, a) = gamma * 1
    np.testing.assert_allclose(q[:, 1], 1.0, atol=0.05)  # Q(1, a) = 1


@pytest.mark.parametrize("aggregation", [pytest.param("mean", marks=pytest.mark.slow), "max"])
def test_probe_action_dependent_reward(aggregation):
    q = _train_probe("probe/ActionReward-v0", aggregation)([[0.0]])
    np.testing.assert_allclose(q[:, 0, 0], 0.0, atol=0.05)  # Q(0, a=0) = 0
    np.testing.assert_allclose(q[:, 0, 1], 1.0, atol=0.05)  # Q(0, a=1) = 1


@pytest.mark.parametrize(
    "do_update", [[True, True, True], pytest.param([True, False, True], marks=pytest.mark.slow)]
)
def test_population_update_equals_per_member_update(do_update):
    """dqn.update_population (scalar branches over the population) == vmap of dqn.update."""
    cfgs = [
        make_config("dqn", hidden_dim=16, batch_size=5, target_update=k, eval_episodes=0)
        for k in (1, 2, 3)
    ]
    pop = Population(cfgs, [0, 1, 2])
    static = pop.program.static
    agents = pop.init(compile_chunk=False).agent.dqn  # no chunk program: none runs here
    batches = jax.vmap(lambda k: _batch(k, 4))(jax.random.split(jax.random.PRNGKey(4), 3))
    mask = jnp.array(do_update)
    pop_update = jax.jit(lambda a, b, h, m: dqn.update_population(static, a, b, h, m))
    ref_update = jax.jit(jax.vmap(lambda a, b, h, m: dqn.update(static, a, b, h, apply=m)))
    for _ in range(3):  # n_updates 0 -> 3: copies at different steps for k = 1, 2, 3
        got, loss, applied = pop_update(agents, batches, pop.hp, mask)
        ref, ref_loss, ref_applied = ref_update(agents, batches, pop.hp, mask)
        np.testing.assert_array_equal(np.asarray(applied), np.asarray(ref_applied))
        np.testing.assert_allclose(np.asarray(loss), np.asarray(ref_loss), rtol=1e-6)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
        agents = got
    assert np.asarray(agents.n_updates).tolist() == [3 * int(m) for m in do_update]


# the CPU's layout in the default suite (the vmapped one equals it: test_seeds.py)
@pytest.mark.parametrize("unroll", ["1", pytest.param("0", marks=pytest.mark.slow)])
def test_engine_steps_as_the_plain_loop_of_the_algorithm_functions(unroll, engine):
    """The fused engine (which chooses each action at the end of the previous step, right
    after the update, and carries it) against the textbook loop written here from the
    algorithm's functions: act, step, store, sample, update, reset on episode end. Same
    actions, observations and rewards in the buffer; same parameters."""
    from rlsweep.algos.common import crossed
    from rlsweep.engine.population import member_key
    from rlsweep.engine.programs import _keys

    engine(unroll=unroll == "1")
    cfg = make_config(
        "dqn",
        hidden_dim=16,  # with batch 8, buffer 10000 and 64 log rows: the suite's most
        batch_size=8,  # shared DQN program
        episodes=40,  # longer than the 300 steps compared
        epsilon_decay=0.97,  # greedy actions from about step 60 on
        target_update=5,
        lr=1e-2,
        seeds=1,
        eval_episodes=0,
    )
    n_steps = 300
    pop = Population([cfg], [3])
    carry = pop.advance(pop.init(), n_steps)
    prog, static = pop.program, pop.program.static
    env = prog.env
    hp = jax.tree.map(lambda x: x[0], pop.hp)

    act = jax.jit(lambda a, o, k: dqn.act(static, a, o, k, hp))
    update = jax.jit(lambda a, b, m: dqn.update(static, a, b, hp, m))
    step = jax.jit(env.step)
    reset = jax.jit(env.reset)
    k_params, k_step, k_reset = _keys(member_key(3))
    agent = dqn.init(k_params, static, hp)
    replay = dqn.replay_init(static)
    obs, env_state = reset(jax.random.fold_in(k_reset, 0))
    episode, ep_length, ends = 0, 0, 0
    for t in range(n_steps):
        k_act, k_env, k_sample = jax.random.split(jax.random.fold_in(k_step, t), 3)
        action = act(agent, obs, k_act)
        next_obs, env_state, reward, terminated = step(k_env, env_state, action)
        replay = dqn.replay_add(
            replay,
            dqn.Transition(obs, action, reward, next_obs, terminated.astype(jnp.float32)),
        )
        do_update = (int(replay.size) >= static.batch_size) & bool(
            crossed(t, t + 1, hp["train_freq"])
        )
        batch = dqn.replay_sample(replay, k_sample, static.batch_size)
        agent, _, _ = update(agent, batch, jnp.bool_(do_update))
        ep_length += 1
        if bool(terminated) or ep_length >= prog.max_steps:
            episode, ep_length, ends = episode + 1, 0, ends + 1
            obs, env_state = reset(jax.random.fold_in(k_reset, episode))
        else:
            obs = next_obs

    assert ends >= 5 and int(agent.n_updates) == n_steps - static.batch_size + 1
    got = jax.tree.map(lambda x: np.asarray(x[0]), carry.agent.replay.data)
    ref = jax.tree.map(np.asarray, replay.data)
    np.testing.assert_array_equal(got.action[:n_steps], ref.action[:n_steps])
    np.testing.assert_allclose(got.obs, ref.obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got.reward, ref.reward)
    assert int(carry.episode[0]) == episode
    for x, y in zip(jax.tree.leaves(carry.agent.dqn.params), jax.tree.leaves(agent.params)):
        np.testing.assert_allclose(np.asarray(x)[0], np.asarray(y), rtol=1e-4, atol=1e-5)
    # and the next chunk (whose first action is chosen afresh) goes on as the plain loop
    carry = pop.advance(carry, 1)
    k_act = jax.random.split(jax.random.fold_in(k_step, n_steps), 3)[0]
    assert int(carry.agent.replay.data.action[0, n_steps]) == int(act(agent, obs, k_act))


def test_both_engines_train_dqn_on_the_generic_cycle_and_log_no_loss_before_an_update():
    """DQN implements the whole contract (``dqn.Agent``: init, act, observe, learn_due,
    learn, at_episode_end, learn_vmapped), and both engines train it through the generic
    cycle (there is no other). An episode that ends before the first update logs a NaN
    TD loss (no update, no loss), in both engines; later episodes log the update's."""
    from rlsweep.engine.host import HostPopulation
    from rlsweep.engine.step import StepProgram

    cfg = make_config(
        "dqn", hidden_dim=16, batch_size=64, buffer_size=1000, episodes=12, eval_episodes=0,
        epsilon_decay=0.9, target_update=10, lr=3e-3,
    )  # fmt: skip
    fused = make_population([cfg] * 2, [0, 1])  # one member's program per seed
    host = HostPopulation([cfg.replace(backend="host")] * 2, [0, 1])
    assert isinstance(fused.program, StepProgram) and isinstance(host.program, StepProgram)
    for res in (fused.run(), host.run()):
        loss, ends = res.metrics["losses/td_loss"], res.end_steps
        assert res.complete and not res.diverged.any()
        # the first update is at the 64th step: episodes ending before it have no loss
        np.testing.assert_array_equal(np.isnan(loss), ends < 64)
        assert (ends < 64).any() and (loss[ends >= 64] > 0).all()
