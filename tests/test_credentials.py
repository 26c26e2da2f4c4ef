"""Storage passwords stay secret: masked in every message, and never written anywhere."""

import os
import subprocess

import pytest
from helpers import cli

from rlsweep.cli import main
from rlsweep.config import ConfigError
from rlsweep.credentials import mask, password, redact, resolve_storage

SECRET = "Zq7-n0t-In-Any-L0g"  # a password that appears nowhere unless it leaks


def test_mask_and_redact():
    url = f"postgresql://bob:{SECRET}@db.example:5432/studies"
    assert password(url) == SECRET
    assert mask(url) == "postgresql://bob:***@db.example:5432/studies"
    # URL-encoded characters: masked in both spellings
    enc = "postgresql+psycopg://bob:p%40ss%2Fw0rd@h/db"
    assert password(enc) == "p@ss/w0rd" and SECRET not in mask(enc)
    assert mask(enc) == "postgresql+psycopg://bob:***@h/db"
    err = f'connection to {url} failed: FATAL for "bob" using {SECRET}; also p%40ss%2Fw0rd'
    assert SECRET not in redact(err, url) and "***" in redact(err, url)
    assert "p%40ss%2Fw0rd" not in redact(err, enc) and "p@ss/w0rd" not in redact(err, enc)
    # no password, or not a URL SQLAlchemy parses: unchanged / masked by hand
    assert mask("sqlite:////tmp/study.db") == "sqlite:////tmp/study.db"
    assert password("redis://u:topsecret@h:6379") == "topsecret"
    assert "topsecret" not in mask("redis://u:topsecret@h:6379")


def test_storage_from_option_file_or_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("RLSWEEP_STORAGE", raising=False)
    assert resolve_storage(None, None) is None
    monkeypatch.setenv("RLSWEEP_STORAGE", "postgresql://env@h/db")
    assert resolve_storage(None, None) == "postgresql://env@h/db"
    f = tmp_path / "storage.txt"
    f.write_text("# the study server\n\npostgresql://file:pw@h/db\n")
    assert resolve_storage(None, str(f)) == "postgresql://file:pw@h/db"
    warned = []
    assert resolve_storage("postgresql://arg:pw@h/db", None, warn=warned.append).startswith(
        "postgresql://arg"
    )
    assert len(warned) == 1 and "ps" in warned[0]
    resolve_storage("postgresql://arg@h/db", None, warn=warned.append)  # no password
    assert len(warned) == 1
    with pytest.raises(ConfigError, match="not both"):
        resolve_storage("sqlite://", str(f))
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(ConfigError, match="holds no storage URL"):
        resolve_storage(None, str(tmp_path / "empty.txt"))
    with pytest.raises(ConfigError, match="--storage-file"):
        resolve_storage(None, str(tmp_path / "missing.txt"))


def test_unreachable_server_error_masks_the_password(tmp_path, monkeypatch, capsys):
    url = f"postgresql://bob:{SECRET}@127.0.0.1:1/studies"  # nothing listens on port 1
    monkeypatch.setenv("RLSWEEP_STORAGE", url)
    args = ["tune", "--algo", "reinforce", "--trials", "1", "--episodes", "2", "--seeds", "1"]
    assert main([*args, "--out", str(tmp_path / "t"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rlsweep: error: cannot open study storage 'postgresql://bob:***@")
    assert SECRET not in err and len(err.strip().splitlines()) == 1
    assert main(["tune-plot"]) == 2  # the same storage, for tune-plot
    err = capsys.readouterr().err
    assert "postgresql://bob:***@" in err and SECRET not in err
    monkeypatch.delenv("RLSWEEP_STORAGE")
    # on the command line: the same error, and a warning about ps first
    assert main([*args, "--out", str(tmp_path / "t"), "--quiet", "--storage", url]) == 2
    err = capsys.readouterr().err
    assert SECRET not in err and "visible to every user" in err


POSTGRES = os.environ.get(
    "RLSWEEP_TEST_POSTGRES", "postgresql://postgres:rlsweep@127.0.0.1:5432/rlsweep_test"
)


def _secret_role() -> str | None:
    """A PostgreSQL role whose password is SECRET (created through the test server's
    superuser URL), or None when no server is reachable."""
    try:
        import sqlalchemy
        from sqlalchemy.engine import make_url

        engine = sqlalchemy.create_engine(POSTGRES, isolation_level="AUTOCOMMIT")
        with engine.connect() as c:  # a role and a database of its own, made afresh
            c.execute(sqlalchemy.text("DROP DATABASE IF EXISTS rlsweep_secret WITH (FORCE)"))
            q = "SELECT 1 FROM pg_roles WHERE rolname = 'rlsweep_secret'"
            if c.execute(sqlalchemy.text(q)).first():
                c.execute(sqlalchemy.text("DROP OWNED BY rlsweep_secret CASCADE"))
                c.execute(sqlalchemy.text("DROP ROLE rlsweep_secret"))
            c.execute(sqlalchemy.text(f"CREATE ROLE rlsweep_secret LOGIN PASSWORD '{SECRET}'"))
            c.execute(sqlalchemy.text("CREATE DATABASE rlsweep_secret OWNER rlsweep_secret"))
        engine.dispose()
        u = make_url(POSTGRES).set(
            username="rlsweep_secret", password=SECRET, database="rlsweep_secret"
        )
        return u.render_as_string(hide_password=False)
    except Exception:
        return None


def _reachable() -> bool:
    try:
        import sqlalchemy

        sqlalchemy.create_engine(POSTGRES).connect().close()
        return True
    except Exception:
        return False


@pytest.mark.skipif(not _reachable(), reason=f"PostgreSQL not reachable at {mask(POSTGRES)}")
def test_no_output_log_or_file_holds_the_password(tmp_path):
    url = _secret_role()
    assert url is not None
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update(
        RLSWEEP_STORAGE=url,
        WANDB_MODE="offline",
        WANDB_DIR=str(tmp_path),
        HOME=str(tmp_path / "home"),
    )
    (tmp_path / "home").mkdir()
    args = ["tune", "--algo", "reinforce", "--trials", "2", "--batch", "2", "--seeds", "1"]
    args += ["--episodes", "3", "--out", str(tmp_path / "t"), "--study", "secret-study"]
    outs = []

    def rlsweep(*argv: str) -> None:
        p = subprocess.run(
            cli(*argv),
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
            timeout=600,
        )
        assert p.returncode == 0, p.stderr
        outs.extend([p.stdout, p.stderr])

    rlsweep(*args, "--wandb", "rlsweep-test")  # with progress bars and W&B
    rlsweep(*args, "--quiet")
    assert "rlsweep_secret:***@" in outs[0]  # the final line names the storage, masked
    rlsweep("tune-plot", "--study-name", "secret-study")
    leaks = [i for i, text in enumerate(outs) if SECRET in text]
    assert not leaks, f"outputs {leaks} hold the password"
    files = [f for f in tmp_path.rglob("*") if f.is_file()]
    assert any(f.suffix == ".wandb" for f in files) and any(f.name == "best.toml" for f in files)
    leaked = [str(f) for f in files if SECRET.encode() in f.read_bytes()]
    assert not leaked
