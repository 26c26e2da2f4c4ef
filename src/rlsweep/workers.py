"""Optuna's RDB storage as the place where many workers meet: opening it safely, heartbeats,
and the retry of a dead worker's trial; and a queue of tasks built on them (``work``).

``tune`` runs its sweeps through these; ``report --storage`` and ``study --storage`` hand
out the grid's programs through ``work``.

Workers that die: every running trial carries a heartbeat (Optuna's RDB heartbeat, written
by a thread of the worker every ``heartbeat`` seconds). Any worker that finds a running
trial whose heartbeat is older than the grace period (three periods) marks it FAIL ("worker
lost") and enqueues it once more with the same parameters and task, so a killed worker
neither leaves the others waiting for a trial nobody runs nor loses what that trial was.
A worker beats for a trial as soon as it has asked for it; a running trial that never beat
(its worker died in between) is failed and enqueued the same way once another worker has
seen it stay beat-less for the grace period, timed on that worker's own clock.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import optuna
import sqlalchemy
import sqlalchemy.exc
from optuna.trial import TrialState
from sqlalchemy import orm

from rlsweep.config import ConfigError
from rlsweep.credentials import mask, redact
from rlsweep.storage import atomic_write

HEARTBEAT_S = 10  # a running trial's heartbeat period; stale after 3 missed beats
WORKER = f"{socket.gethostname()}:{os.getpid()}"  # recorded on every trial this process asks


@contextlib.contextmanager
def experimental_ok():
    """Optuna 4 warns that constant_liar and the RDB heartbeat are experimental: we know."""

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


@contextlib.contextmanager
def storage_errors(storage: str):
    """Turn a database error raised while a study runs (a server gone away) into a one-line
    ConfigError that names the storage with its password masked."""
    try:
        yield
    except ConfigError:
        raise
    except Exception as e:
        if not isinstance(
            e, (sqlalchemy.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError)
        ):
            raise
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConfigError(f"study storage {mask(storage)!r}: {redact(msg, storage)}") from None


@contextlib.contextmanager
def opening(storage: str) -> Iterator[None]:
    """Turn a failure to open ``storage`` (a missing driver, an unreachable server, a bad
    URL) into a one-line ConfigError that names it with its password masked."""
    try:
        yield
    except ImportError as e:
        raise ConfigError(
            f"storage {storage.split(':')[0]!r} needs a driver: {redact(str(e), storage)}"
        ) from None
    except (ConfigError, optuna.exceptions.DuplicatedStudyError):
        raise
    except Exception as e:  # sqlalchemy errors: unreachable server, bad URL
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConfigError(
            f"cannot open study storage {mask(storage)!r}: {redact(msg, storage)}"
        ) from None


def rdb_storage(url: str, heartbeat: int):
    """An RDB storage whose running trials beat every ``heartbeat`` s and go stale after 3."""

    kw = dict(heartbeat_interval=heartbeat, grace_period=3 * heartbeat)
    with experimental_ok(), _schema_lock(url):
        try:  # Optuna >= 4.9 names the callback so; older 4.x call it failed_trial_callback
            return optuna.storages.RDBStorage(url, heartbeat_stale_trial_callback=_retry_once, **kw)
        except TypeError:
            return optuna.storages.RDBStorage(url, failed_trial_callback=_retry_once, **kw)


@contextlib.contextmanager
def _schema_lock(url: str):
    """Hold a lock shared by every process that opens the storage ``url`` while this one
    opens it, so that workers started together on a fresh database do not create Optuna's
    tables at once.

    Optuna's RDBStorage checks for its tables, then creates them, then inserts its version
    row: two processes in that window fail, one of them with PostgreSQL's
    ``UniqueViolation`` on ``pg_type_typname_nsp_index`` or ``DuplicateTable``, or
    SQLite's ``table alembic_version already exists`` (seen with 4 processes on a fresh
    database, tests/test_tune.py). PostgreSQL: a session advisory lock, released when its
    connection closes, a killed holder's too. SQLite: ``flock`` on the database's folder
    (not the file, whose POSIX locks are SQLite's own). Other databases open unlocked."""

    dialect = url.split(":", 1)[0].split("+", 1)[0]
    if dialect == "postgresql":
        engine = sqlalchemy.create_engine(url, poolclass=sqlalchemy.pool.NullPool)
        try:
            with engine.connect() as conn:
                conn.execute(sqlalchemy.text("SELECT pg_advisory_lock(:k)"), {"k": _LOCK_KEY})
                try:
                    yield
                finally:
                    conn.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:k)"), {"k": _LOCK_KEY})
        finally:
            engine.dispose()
        return
    folder = None
    if dialect == "sqlite" and url.startswith("sqlite:///"):
        path = url[len("sqlite:///") :].split("?", 1)[0]
        if path and path != ":memory:":
            folder = os.path.dirname(os.path.abspath(path))
    if folder is None or not os.path.isdir(folder):
        yield  # in memory, or a folder that is not there: SQLite's own error follows
        return
    import fcntl  # POSIX only

    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


_LOCK_KEY = int.from_bytes(
    hashlib.sha256(b"rlsweep optuna schema").digest()[:8], "big", signed=True
)


def _retry_once(study, trial) -> None:
    """Failed-trial callback of the storage, for a trial whose worker stopped beating
    (a finished trial takes no more attributes: the retry says why)."""
    requeue(study, trial, "worker lost (no heartbeat)")


def requeue(study, trial, reason: str) -> None:
    """Enqueue a failed trial's parameters (and a queue's task, ``work``) once more; never a
    retry of a retry."""
    if "retry_of" in trial.user_attrs:
        return
    task = {"task": trial.user_attrs["task"]} if "task" in trial.user_attrs else {}
    study.enqueue_trial(
        trial.params, user_attrs={**task, "retry_of": trial.number, "retry_reason": reason}
    )


def tell(study, trial, log, *args, **kwargs) -> bool:
    """``study.tell`` that survives the trial having been finished meanwhile by another
    worker: failed (this one stopped beating for longer than the grace period), or told
    (on SQLite two workers' asks can pop one waiting trial; ``work`` claims against it)."""

    try:
        study.tell(trial, *args, **kwargs)
        return True
    except optuna.exceptions.UpdateFinishedTrialError:
        log(f"trial {trial.number}: already failed by another worker; result dropped")
        return False
    except ValueError as e:  # Optuna's "Cannot tell a COMPLETE trial." and the like
        if not str(e).startswith("Cannot tell a"):
            raise
        log(f"trial {trial.number}: already finished by another worker; result dropped")
        return False


def fail_stale(study, beatless: dict[int, float], grace: float) -> None:
    """FAIL (and enqueue again) the running trials of dead workers: those whose heartbeat
    is older than the grace period (Optuna's rule), and those that never beat at all and
    have stayed so for ``grace`` seconds since this worker first saw them (``beatless``
    maps trial id -> first seen, ``time.monotonic``). Optuna skips beat-less trials; a
    worker killed between ``ask`` and its first beat would otherwise leave every other
    worker waiting for that trial forever. The worker's own clock, not the trial's start
    time, so that clocks and time zones of other machines do not matter."""

    with experimental_ok():
        optuna.storages.fail_stale_trials(study)
    ids = set(beatless_running_ids(study))
    now = time.monotonic()
    for i in list(beatless):
        if i not in ids:
            del beatless[i]
    storage = study._storage
    for i in ids:
        if now - beatless.setdefault(i, now) < grace:
            continue
        del beatless[i]
        try:
            if not storage.set_trial_state_values(i, state=TrialState.FAIL):
                continue
        except optuna.exceptions.UpdateFinishedTrialError:
            continue  # it finished, or another worker failed it first
        requeue(study, storage.get_trial(i), "worker lost before its first heartbeat")


def beatless_running_ids(study) -> list[int]:
    """Ids of the study's running trials with no heartbeat record ([] for a storage
    without heartbeats, or if Optuna's storage internals are not as expected)."""

    storage = getattr(study._storage, "_backend", study._storage)  # Optuna's cache wraps it
    if not isinstance(storage, optuna.storages.RDBStorage) or not storage.heartbeat_interval:
        return []
    try:
        from optuna.storages._rdb import models  # no public Optuna API lists trials that never beat

        session = storage.scoped_session()
        try:
            rows = (
                session.query(models.TrialModel)
                .options(orm.selectinload(models.TrialModel.heartbeats))
                .filter(models.TrialModel.state == TrialState.RUNNING)
                .filter(models.TrialModel.study_id == study._study_id)
                .all()
            )
            ids = [t.trial_id for t in rows if not t.heartbeats]
            session.commit()
        finally:
            session.close()
        return ids
    except Exception:  # an Optuna version with other internals: Optuna's rule only
        return []


def beat(study, trial) -> None:
    with contextlib.suppress(Exception):  # no heartbeats, or a hiccup: the thread beats again
        if study._storage.get_heartbeat_interval():
            study._storage.record_heartbeat(trial._trial_id)


class Heartbeat:
    """Beats for a batch of running trials from a background thread (JAX releases the
    GIL while a chunk runs, so the beats go on during training and compilation)."""

    def __init__(self, study, trials, interval: float):
        self.storage, self.ids, self.interval = (
            study._storage,
            [t._trial_id for t in trials],
            interval,
        )
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while True:
            for i in self.ids:
                # a finished trial, or a storage hiccup: try again at the next beat
                with contextlib.suppress(Exception):
                    self.storage.record_heartbeat(i)
            if self.done.wait(self.interval):
                return

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.done.set()
        self.thread.join()


# --- a queue of tasks ------------------------------------------------------------------
#
# A queue is an Optuna study whose trials are tasks: each task one enqueued (WAITING)
# trial, carrying its name as the user attribute "task". A worker takes one by Optuna's
# ask (which pops the oldest waiting trial; with PostgreSQL's row lock no two workers get
# the same one, and ``work``'s claims see to it on SQLite), beats for it while it works,
# and tells it COMPLETE (its value: the seconds it took). A dead worker's task is failed and enqueued again by the heartbeat rule above, so
# another worker resumes it (from its checkpoint, where the task keeps one).

FILL_WAIT_S = 120  # how long a joining worker waits for the first worker to fill the queue


@dataclass
class Shared:
    """Programs shared by many workers through an Optuna storage (``report --storage``).
    ``last`` is set by every queue this worker works: whether it finished the queue's last
    task (or found every task finished when it joined), and so writes what comes after;
    ``workers``: how many workers completed its tasks."""

    storage: str
    heartbeat: int = HEARTBEAT_S
    last: bool = True
    workers: int = 1


def queue_name(tasks: list[str], folder: Path) -> str:
    """A queue's study name: a hash of its tasks and the folder they write, so that every
    worker given the same tasks and folder joins the same queue, and a queue of other
    tasks, or of the same tasks into another folder, never does."""
    blob = json.dumps([tasks, str(Path(folder).resolve())])
    return "rlsweep-queue-" + hashlib.sha256(blob.encode()).hexdigest()[:16]


def open_queue(storage: str, tasks: list[str], folder: Path, heartbeat: int):
    """The queue of ``tasks`` writing into ``folder``, in ``storage``: created and filled
    by the first worker to ask for it, joined by the others once it is filled.

    The first worker writes a marker into ``folder`` that names the queue; a joining
    worker checks that it finds it there, so that workers that do not share one folder
    are refused at once, not after training into folders the others never read. A worker
    that reaches the same folder by another path (another mount point) would name another
    queue: it finds the marker naming the first, and is refused too."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    name = queue_name(tasks, folder)
    tasks_hash = hashlib.sha256(json.dumps(tasks).encode()).hexdigest()[:16]
    marker = Path(folder) / f".rlsweep-queue-{tasks_hash}"
    found = marker.read_text().split() if marker.is_file() else []
    if found and found[0] != name:
        raise ConfigError(
            f"{str(folder)!r} is already written by queue {found[0]} of the same programs, "
            f"whose workers reach it as {found[1]!r}: give every worker that same path"
        )
    with opening(storage):
        rdb = rdb_storage(storage, heartbeat)
        try:
            study = optuna.create_study(study_name=name, storage=rdb, load_if_exists=False)
            created = True
        except optuna.exceptions.DuplicatedStudyError:
            study = optuna.load_study(study_name=name, storage=rdb)
            created = False
    if created:
        atomic_write(marker, f"{name} {Path(folder).resolve()}\n")
        for task in tasks:
            study.enqueue_trial({}, user_attrs={"task": task})
        study.set_user_attr("tasks", tasks)
        return study
    deadline = time.monotonic() + FILL_WAIT_S
    while "tasks" not in study.user_attrs:
        if time.monotonic() > deadline:
            raise ConfigError(
                f"queue {name!r} in {mask(storage)!r} was created but never filled (its "
                f"first worker died at once?); delete the study ('optuna delete-study "
                f"--study-name {name}') and start again"
            )
        time.sleep(0.5)
    if not marker.is_file():  # read again: the first worker writes it before filling
        raise ConfigError(
            f"{str(folder)!r} is not the folder the first worker of queue {name!r} writes "
            f"({marker.name} is not there): give every worker one folder they share (--out)"
        )
    return study


def work(
    study,
    tasks: list[str],
    do: Callable[[str], bool],
    *,
    heartbeat: int = HEARTBEAT_S,
    should_stop: Callable[[], bool] | None = None,
    log: Callable[[str], None] = print,
    claims: Path | None = None,
) -> bool | None:
    """Take the queue's tasks one at a time and ``do(task)`` each (True: done; False:
    stopped, and the task goes back to the queue), until every task is complete; while
    the tasks left are all running in other workers, wait, so that a dead worker's task
    is taken again here. A task whose every try failed is enqueued again when a worker
    joins, so a rerun retries it; while working, a task failed twice stops every worker
    with a ConfigError that says why.

    Returns True if this worker completed the queue's last task, or found every task
    complete when it joined (a rerun); False if another worker completed the last one;
    None if stopped. The last task is the one with the latest completion in the storage,
    which every worker reads alike.

    ``claims``: a folder every worker shares, where a worker claims each trial it asked
    for by creating a file of its number (``O_EXCL``: one creator wins). Optuna's ``ask``
    pops a waiting trial with a read, then a write, and SQLite takes no row lock in
    between: two workers can pop the same trial (seen with two workers on one SQLite
    file, each then training the same task). The worker that loses the claim leaves the
    trial to the one that won it."""
    wanted = set(tasks)
    beatless: dict[int, float] = {}
    mine: set[int] = set()
    joined, waiting = True, False
    while True:
        if should_stop is not None and should_stop():
            return None
        fail_stale(study, beatless, 3 * heartbeat)
        trials = [t for t in study.get_trials(deepcopy=False) if t.user_attrs.get("task") in wanted]
        complete = {t.user_attrs["task"]: t for t in trials if t.state == TrialState.COMPLETE}
        if len(complete) == len(wanted):
            last = max(complete.values(), key=lambda t: (t.datetime_complete, t.number))
            return joined or last.number in mine
        states = {}
        for t in trials:
            states.setdefault(t.user_attrs["task"], set()).add(t.state)
        live = (TrialState.WAITING, TrialState.RUNNING, TrialState.COMPLETE)
        dead = [task for task in tasks if not states.get(task, set()) & set(live)]
        if dead and joined:  # failed in every try before this worker came: try again
            for task in dead:
                study.enqueue_trial({}, user_attrs={"task": task})
            joined = False
            continue
        joined = False
        if dead:
            reasons = sorted(
                {
                    t.user_attrs.get("fail_reason", "worker lost")
                    for t in trials
                    if t.user_attrs["task"] in dead
                }  # fmt: skip
            )
            raise ConfigError(
                f"{len(dead)} task(s) failed in every try ({'; '.join(reasons)}); rerun to "
                f"try again: {', '.join(dead)}"
            )
        if not any(t.state == TrialState.WAITING for t in trials):
            if not waiting:
                running = sum(t.state == TrialState.RUNNING for t in trials)
                log(
                    f"waiting for {running} program(s) running in other workers (a dead "
                    f"worker's program is taken again after {3 * heartbeat} s without a heartbeat)"
                )
            waiting = True
            time.sleep(min(1.0, heartbeat))
            continue
        waiting = False
        with warnings.catch_warnings():  # the heartbeat is ours (Heartbeat), not optimize's
            warnings.filterwarnings("ignore", message="Heartbeat of storage")
            trial = study.ask()
        beat(study, trial)  # at once: a trial that never beat is not stale
        if claims is not None and not _claim(claims, trial.number):
            continue  # another worker popped this trial too, and holds it
        trial.set_user_attr("worker", WORKER)
        task = trial.user_attrs.get("task")
        if task not in wanted or task in complete:  # the queue emptied meanwhile
            trial.set_user_attr("surplus", True)
            study.tell(trial, state=TrialState.PRUNED)
            continue
        t0 = time.perf_counter()
        try:
            with Heartbeat(study, [trial], heartbeat):
                done = do(task)
        except Exception as e:
            trial.set_user_attr("fail_reason", f"{type(e).__name__}: {e}"[:500])
            tell(study, trial, log, state=TrialState.FAIL)
            raise
        if not done:
            trial.set_user_attr("fail_reason", "stopped before the end")
            if tell(study, trial, log, state=TrialState.FAIL):
                requeue(study, study.get_trials(deepcopy=False)[trial.number], "stopped")
            return None
        if tell(study, trial, log, time.perf_counter() - t0):
            mine.add(trial.number)


def _claim(folder: Path, number: int) -> bool:
    """Create ``folder/number`` if no worker has: whether this worker did."""
    folder.mkdir(parents=True, exist_ok=True)
    try:
        os.close(os.open(folder / str(number), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True
