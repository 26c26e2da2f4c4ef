import pytest

from rlsweep import from_dict, make_config
from rlsweep.config import ConfigError, DQNConfig, ReinforceConfig, load_toml


def test_defaults_follow_spec():
    c = make_config("dqn")
    assert (
        c.gamma,
        c.epsilon_start,
        c.epsilon_min,
        c.buffer_size,
        c.episodes,
        c.max_steps,
        c.seeds,
        c.train_freq,
    ) == (0.99, 1.0, 0.01, 10_000, 500, 500, 5, 1)
    r = make_config("reinforce")
    assert r.baseline == "none" and r.gamma == 0.99


def test_static_and_traced_split():
    c = make_config("dqn")
    traced = set(c.traced_values())
    assert traced == {
        "aggregation",
        "lr",
        "gamma",
        "epsilon_start",
        "epsilon_min",
        "epsilon_decay",
        "target_update",
        "train_freq",
        "double",
    }
    static = {k for k, _ in c.static_key()[1:]}
    assert {"hidden_dim", "batch_size", "buffer_size", "episodes", "env"} <= static
    assert not static & traced
    # Traced changes keep the program; static changes do not.
    assert c.replace(lr=0.5).static_key() == c.static_key()
    assert c.replace(hidden_dim=64).static_key() != c.static_key()
    # Mean and max aggregation share one program (aggregation is traced), and so do plain
    # and Double DQN.
    assert c.replace(aggregation="max").static_key() == c.static_key()
    assert c.replace(double=True).static_key() == c.static_key()
    # Seeds do not change the program either (more members, same program).
    assert c.replace(seeds=3, seed=7).static_key() == c.static_key()


def test_toml_round_trip_and_hash(tmp_path):
    c = make_config("reinforce", baseline="td0", lr_policy=0.00228, hidden_dim=128)
    p = tmp_path / "c.toml"
    p.write_text(c.to_toml())
    back = from_dict(load_toml(p))
    assert back == c and back.config_hash() == c.config_hash()
    assert c.replace(lr_value=0.5).config_hash() != c.config_hash()


def test_fields_added_later_keep_older_runs_hashes():
    """A run folder written before ``double`` and ``env_modules`` existed: its config.toml
    lacks them, and the configuration it loads into has the hash of exactly that file, so
    a finished run is still found and reused."""
    import hashlib
    import json
    import tomllib

    from rlsweep.cli import _config_from_args, build_parser

    old = 'algo = "dqn"\nenv = "CartPole-v1"\n' + "".join(
        f"{k} = {json.dumps(v)}\n"
        for k, v in make_config("dqn").to_dict().items()
        if k not in ("algo", "env")
    )
    data = tomllib.loads(old)
    # the keys of a DQN run's config.toml before either field existed
    assert set(data) == {
        "algo", "env", "seeds", "seed", "episodes", "max_steps", "hidden_dim", "gamma",
        "eval_episodes", "backend", "aggregation", "lr", "batch_size", "buffer_size",
        "epsilon_start", "epsilon_min", "epsilon_decay", "target_update", "train_freq",
    }  # fmt: skip
    blob = json.dumps(data, sort_keys=True).encode()
    assert from_dict(data).config_hash() == hashlib.sha256(blob).hexdigest()[:12]
    on = from_dict({**data, "double": True})
    assert on.config_hash() != from_dict(data).config_hash() and "double = true" in on.to_toml()
    args = build_parser().parse_args(["train", "--algo", "dqn", "--double", "true"])
    assert _config_from_args(args).double is True
    with pytest.raises(ConfigError, match="double=1 is not true or false"):
        make_config("dqn", double=1)


def test_int_given_for_float_is_accepted():
    assert from_dict({"algo": "dqn", "lr": 1}).lr == 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(algo="dqn", lr=-1e-3), r"^lr=-0.001 is out of range; must be > 0.0$"),
        (dict(algo="dqn", gamma=0.0), r"gamma=0.0 is out of range"),
        (dict(algo="dqn", gamma=1.5), r"gamma=1.5 is out of range"),
        (dict(algo="dqn", epsilon_decay=0.0), r"epsilon_decay=0.0 is out of range"),
        (dict(algo="dqn", batch_size=128, buffer_size=100), r"batch_size=128 is larger"),
        (
            dict(algo="dqn", aggregation="sum"),
            r"aggregation='sum' is not allowed; choose one of: "
            r"mean, max",
        ),
        (dict(algo="reinforce", baseline="critic"), r"baseline='critic' is not allowed"),
        (dict(algo="dqn", seeds=0), r"seeds=0 is out of range"),
        (dict(algo="dqn", episodes="10"), r"episodes='10' is not an integer"),
        (dict(algo="dqn", lr=float("nan")), r"lr=nan must be a finite number"),
        (dict(algo="dqn", lrr=0.1), r"unknown key 'lrr' for algo 'dqn'; did you mean 'lr'\?"),
        (dict(algo="dqn", lr_policy=0.1), r"unknown key 'lr_policy'"),
        (dict(algo="a2c"), r"algo='a2c' is not allowed"),
        (dict(lr=0.1), r"missing 'algo'"),
    ],
)
def test_validation_messages(kwargs, match):
    with pytest.raises(ConfigError, match=match) as e:
        from_dict(kwargs)
    assert "\n" not in str(e.value)


def test_malformed_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("algo = 'dqn'\nlr = = 3\n")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_toml(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_toml(tmp_path / "missing.toml")


def test_classes():
    assert isinstance(make_config("dqn"), DQNConfig)
    assert isinstance(make_config("reinforce"), ReinforceConfig)
