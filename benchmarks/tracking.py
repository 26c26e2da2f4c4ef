"""What tracking costs: the same training with no tracker, with TensorBoard event files,
and with Weights & Biases (offline, so no network enters the figure).

    python benchmarks/tracking.py [--preset cartpole-reinforce-td0] [--episodes 500] [--seeds 5]

Each row trains the preset once (``rlsweep.experiment.train_together``, as ``rlsweep
train`` does), the untracked one first and last so that the machine's drift shows. Columns:
the training time the engine reports (the chunk loop), the whole call's wall time
(compilation and Gymnasium evaluation included), and the seconds spent inside the
tracker's own calls (run creation, one ``log`` per episode and seed, ``finish``), and the
seconds the chunk loop waited between chunks (``summary["program"]["host_callbacks_s"]``:
the progress bar, and handing the writers their copy of the chunk), with that time as a
share of the training time. The writers run in a thread of their own beside the next
chunk (``monitor.Background``); with ``PYTHONPATH`` at a commit before it, they ran in the
loop and the loop waited for all of their time.

Run nothing else meanwhile: the machine's two cores are the measurement.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def _timed(cls, names, box):
    """Wrap ``cls``'s methods so that the seconds spent in them add up in ``box``."""
    for name in names:
        f = getattr(cls, name)

        def wrapper(self, *a, _f=f, **k):
            t0 = time.perf_counter()
            try:
                return _f(self, *a, **k)
            finally:
                box[0] += time.perf_counter() - t0

        setattr(cls, name, wrapper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cartpole-reinforce-td0")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()

    from rlsweep import from_dict
    from rlsweep.experiment import train_together
    from rlsweep.monitor import TensorBoardLogger
    from rlsweep.presets import load_preset
    from rlsweep.tracking import WandbLogger, WandbSettings

    cfg = from_dict({**load_preset(args.preset), "episodes": args.episodes, "seeds": args.seeds})
    tb_box, wb_box = [0.0], [0.0]
    _timed(TensorBoardLogger, ("__init__", "__call__", "close"), tb_box)
    _timed(WandbLogger, ("__init__", "__call__", "finish"), wb_box)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        os.environ["WANDB_MODE"] = "offline"
        os.environ["WANDB_DIR"] = d
        modes = ["none", "tensorboard", "wandb", "none"]
        for mode in modes:
            tb_box[0] = wb_box[0] = 0.0
            kw = {}
            if mode == "tensorboard":
                kw["tensorboard"] = Path(d) / "tb"
            if mode == "wandb":
                kw["wandb"] = WandbSettings("rlsweep-bench")
            t0 = time.perf_counter()
            (r,) = train_together([cfg], **kw)
            wall = time.perf_counter() - t0
            spent = tb_box[0] + wb_box[0]
            s = r.summary
            # what the chunk loop waited for: recorded since the writers run in a thread
            # of their own; before, they ran in the loop, so it waited for all of them
            waited = s["program"].get("host_callbacks_s", spent)
            rows.append(
                [
                    mode,
                    f"{s['env_steps']:,}",
                    f"{s['train_time_s']:.1f}",
                    f"{s['env_steps_per_s']:,.0f}",
                    f"{wall:.1f}",
                    f"{spent:.2f}",
                    f"{waited:.2f}",
                    f"{100 * waited / s['train_time_s']:.1f}%",
                ]
            )
            print("  " + " | ".join(rows[-1]), flush=True)
    head = [
        "tracker",
        "env steps",
        "train s",
        "steps/s",
        "wall s",
        "in tracker s",
        "loop waited s",
        "waited / train",
    ]
    print(f"\n{args.preset}, {args.seeds} seeds, {args.episodes} episodes:\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---:" if i else "---" for i in range(len(head))) + "|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
