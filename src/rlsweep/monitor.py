"""What the host does between chunks: progress bar and TensorBoard event files."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from rlsweep.engine.population import ChunkInfo


class ProgressBar:
    """Episodes done (all seeds), mean recent return and environment steps per second."""

    def __init__(
        self, total_episodes: int, description: str, enabled: bool = True, recent: int = 10
    ):
        from tqdm.auto import tqdm

        self.recent = recent
        self.bar = tqdm(
            total=total_episodes,
            desc=description,
            unit="ep",
            disable=not enabled,
            dynamic_ncols=True,
            file=sys.stderr,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} ep "
            "[{elapsed}<{remaining}{postfix}]",
        )

    def __call__(self, info: ChunkInfo) -> None:
        done = int(info.episodes_done.sum())
        recent = [
            info.returns[m, max(0, k - self.recent) : k].mean()
            for m, k in enumerate(info.episodes_done)
            if k > 0
        ]
        sps = info.total_steps.sum() / max(info.elapsed_s, 1e-9)
        post = f"return={np.mean(recent):.1f}" if recent else "return=–"
        self.bar.set_postfix_str(f"{post}, {sps:,.0f} steps/s", refresh=False)
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()


class TensorBoardLogger:
    """Per-episode metrics as TensorBoard events, one run folder per seed, written between
    chunks. Keys are namespaced (``charts/episodic_return``, ``losses/td_loss``); the step
    axis is the member's environment step at the end of the episode."""

    def __init__(self, logdir: str | Path, seeds: list[int], run_name: str):
        from tensorboardX import SummaryWriter

        self.root = Path(logdir) / run_name
        self.writers = [SummaryWriter(str(self.root / f"seed_{s}")) for s in seeds]
        self.written = np.zeros(len(seeds), dtype=np.int64)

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
    """Read the scalars of every event file under ``path`` (no TensorFlow needed)."""
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    for f in sorted(Path(path).rglob("events.out.tfevents.*")):
        data = f.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[pos : pos + 8])
            record = data[pos + 12 : pos + 12 + length]
            pos += 12 + length + 4
            event = event_pb2.Event()
            event.ParseFromString(record)
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out
