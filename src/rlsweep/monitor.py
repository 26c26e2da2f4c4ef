"""What the host does between chunks: progress bar, and the writers (TensorBoard event
files, W&B) that run beside the next chunk in a thread of their own (``Background``)."""

from __future__ import annotations

import queue
import struct
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from rlsweep.progress import ChunkInfo, listen


class ProgressBar:
    """Episodes done (all seeds), mean recent return, environment steps per second and the
    time left (``remaining_seconds``). While the run waits for a compilation
    (``progress.compiling``) the bar says so, with its seconds, every half second."""

    def __init__(
        self, total_episodes: int, description: str, enabled: bool = True, recent: int = 10
    ):
        self.recent = recent
        self._post = ""  # what the last chunk showed
        self._compiling: tuple[str, float] | None = None
        self._closed = threading.Event()
        self._ticker: threading.Thread | None = None
        self._unlisten = listen(self._on_compile) if enabled else (lambda: None)
        self.history: list[tuple[float, int, int]] = []  # (elapsed, steps, active members)
        self.bar = tqdm(
            total=total_episodes,
            desc=description,
            unit="ep",
            disable=not enabled,
            dynamic_ncols=True,
            file=sys.stderr,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} ep "
            "[{elapsed}{postfix}]",
        )

    def __call__(self, info: ChunkInfo) -> None:
        done = int(info.episodes_done.sum())
        recent = [
            info.returns[m, max(0, k - self.recent) : k].mean()
            for m, k in enumerate(info.episodes_done)
            if k > 0
        ]
        sps = info.total_steps.sum() / max(info.elapsed_s, 1e-9)
        left = self.remaining_seconds(info)
        eta = "<?" if left is None else "<" + _clock(left)
        post = f"return={np.mean(recent):.1f}" if recent else "return=–"
        self._post = f"{eta}, {post}, {sps:,.0f} steps/s"
        if self._compiling is None:
            self.bar.set_postfix_str(self._post, refresh=False)
        self.bar.update(done - self.bar.n)

    def _on_compile(self, what: str | None, started: float | None) -> None:
        self._compiling = None if what is None else (what, started)
        if what is None:
            self.bar.set_postfix_str(self._post)
        elif self._ticker is None:
            self._ticker = threading.Thread(target=self._tick, daemon=True)
            self._ticker.start()

    def _tick(self) -> None:
        """While a compilation runs: "compiling <what>, N s" in the bar."""
        while not self._closed.wait(0.5):
            now = self._compiling
            if now is not None:
                what, started = now
                self.bar.set_postfix_str(f"compiling {what}, {time.perf_counter() - started:.0f} s")

    def remaining_seconds(self, info: ChunkInfo, window_s: float = 30.0) -> float | None:
        """Time left, from the members' remaining steps rather than episodes: a member's
        remaining episodes times the mean length of its last ``recent`` ones, run at the
        rate (member-steps per second per busy core) of the last ``window_s`` seconds.
        Members run side by side on ``info.cores`` cores, one member on one core at a
        time, so the time left is the larger of the total over all cores and the longest
        single member's remaining steps."""
        steps = int(info.total_steps.sum())
        n_episodes = info.returns.shape[1]
        active = (info.episodes_done < n_episodes) & ~info.diverged
        self.history.append((info.elapsed_s, steps, int(active.sum())))
        past = [h for h in self.history if info.elapsed_s - h[0] >= window_s]
        t0, s0, a0 = past[-1] if past else self.history[0]
        if info.elapsed_s <= t0 or steps <= s0:
            return None
        busy = max(1, min(info.cores, a0))
        per_core = (steps - s0) / (info.elapsed_s - t0) / busy
        remaining = []
        for m in np.flatnonzero(active):
            k = int(info.episodes_done[m])
            if k == 0:
                return None  # no episode yet to say how long they are
            mean_len = info.lengths[m, max(0, k - self.recent) : k].mean()
            remaining.append((n_episodes - k) * mean_len)
        if not remaining:
            return 0.0
        remaining = np.asarray(remaining)
        return float(max(remaining.sum() / info.cores, remaining.max()) / per_core)

    def close(self) -> None:
        self._unlisten()
        self._closed.set()
        if self._ticker is not None:
            self._ticker.join()
        self.bar.close()


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Background:
    """Host-side writers (TensorBoard events, W&B) run in a thread of their own, on a copy
    of each chunk's view: the chunk loop hands the copy over and goes on with the next
    chunk while they write. At most ``depth`` views wait; beyond that the loop waits
    for the writers. ``close`` waits until every view is written and raises, there or at
    the next chunk, what a writer raised."""

    def __init__(self, writers: list[Callable[[ChunkInfo], None]], depth: int = 4):
        self.writers = writers
        self.queue: queue.Queue = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._work, name="rlsweep-writers", daemon=True)
        self.thread.start()

    def __call__(self, info: ChunkInfo) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put(_copy(info))  # the engine may reuse the arrays' memory next chunk

    def _work(self) -> None:
        while (info := self.queue.get()) is not None:
            if self.error is None:
                try:
                    for w in self.writers:
                        w(info)
                except BaseException as e:  # raised in the caller's thread
                    self.error = e

    def close(self) -> None:
        if self.thread.is_alive():
            self.queue.put(None)
            self.thread.join()
        if self.error is not None:
            error, self.error = self.error, None
            raise error


def _copy(info: ChunkInfo) -> ChunkInfo:
    return ChunkInfo(
        np.array(info.episodes_done),
        np.array(info.total_steps),
        np.array(info.returns),
        np.array(info.lengths),
        np.array(info.end_steps),
        {k: np.array(v) for k, v in info.metrics.items()},
        np.array(info.diverged),
        info.elapsed_s,
        info.cores,
    )


class TensorBoardLogger:
    """Per-episode metrics as TensorBoard events, one run folder per seed, written between
    chunks. Keys are namespaced (``charts/episodic_return``, ``losses/td_loss``); the step
    axis is the member's environment step at the end of the episode."""

    def __init__(
        self, logdir: str | Path, seeds: list[int], run_name: str, start: ChunkInfo | None = None
    ):
        """``start``: the members as a resumed run restored them. Their episodes so far
        are not written again, and each seed's new event file starts with a purge at the
        checkpoint's step (TensorBoard's ``purge_step``), so that what a killed process
        wrote after its last checkpoint is shown once, not twice."""
        from tensorboardX import SummaryWriter  # only a run that writes events loads it

        self.root = Path(logdir) / run_name
        self.written = np.zeros(len(seeds), dtype=np.int64)
        purge = [None] * len(seeds)
        if start is not None:
            self.written[:] = start.episodes_done
            purge = [int(t) + 1 for t in start.total_steps]
        # a file name of its own (tensorboardX names files to the second), in time order
        suffix = f".{time.time_ns():020d}"
        self.writers = [
            SummaryWriter(str(self.root / f"seed_{s}"), purge_step=p, filename_suffix=suffix)
            for s, p in zip(seeds, purge)
        ]

    def __call__(self, info: ChunkInfo) -> None:
        for m, w in enumerate(self.writers):
            for e in range(int(self.written[m]), int(info.episodes_done[m])):
                step = int(info.end_steps[m, e])
                w.add_scalar("charts/episodic_return", float(info.returns[m, e]), step)
                w.add_scalar("charts/episodic_length", float(info.lengths[m, e]), step)
                w.add_scalar("charts/episode", e + 1, step)
                for k, v in info.metrics.items():
                    w.add_scalar(k, float(v[m, e]), step)
            self.written[m] = info.episodes_done[m]
            w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


def read_tensorboard_scalars(path: str | Path) -> dict[str, list[tuple[int, float]]]:
    """Read the scalars of every event file under ``path`` (no TensorFlow needed), as
    TensorBoard shows them: in each folder, a file's ``SessionLog.START`` at step s (a
    ``purge_step``) drops the earlier files' events at steps >= s."""
    from tensorboardX.proto import event_pb2  # as TensorBoardLogger

    out: dict[str, list[tuple[int, float]]] = {}
    folders: dict[Path, list[Path]] = {}
    for f in sorted(Path(path).rglob("events.out.tfevents.*")):
        folders.setdefault(f.parent, []).append(f)
    for files in folders.values():
        seen: dict[str, list[tuple[int, float]]] = {}
        for f in files:
            data = f.read_bytes()
            pos = 0
            while pos + 12 <= len(data):
                (length,) = struct.unpack("<Q", data[pos : pos + 8])
                record = data[pos + 12 : pos + 12 + length]
                pos += 12 + length + 4
                event = event_pb2.Event()
                event.ParseFromString(record)
                if event.session_log.status == event_pb2.SessionLog.START:
                    for tag in seen:
                        seen[tag] = [(t, v) for t, v in seen[tag] if t < event.step]
                for v in event.summary.value:
                    seen.setdefault(v.tag, []).append((event.step, v.simple_value))
        for tag, points in seen.items():
            out.setdefault(tag, []).extend(points)
    return out
