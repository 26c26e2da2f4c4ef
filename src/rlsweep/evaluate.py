"""Evaluate a trained run and record videos of its greedy policy.

``evaluate_run(run)`` replays each seed's greedy policy in ``gymnasium.make(env)`` (in
the run's JAX environment where Gymnasium has no such task: MinAtar, bsuite, a user's
own), with the same evaluation seeds as the evaluation that ends training (``rlsweep.envs.gym_eval``),
so on a loaded run it reproduces ``eval.csv``. ``record_video(run, seed, "out.gif")``
renders one greedy episode (the first evaluation episode of that seed) to a GIF (Pillow)
or an MP4 (``pip install 'rlsweep[video]'``: imageio and imageio-ffmpeg).
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path

import gymnasium
import numpy as np

from rlsweep.config import ConfigError
from rlsweep.envs.gym_eval import eval_seed, evaluate, has_gymnasium_twin
from rlsweep.storage import atomic_path, atomic_write

VIDEO_FORMATS = (".gif", ".mp4")
VIDEO_EXTRA = "pip install 'rlsweep[video]'"


def _seed_index(run, seed: int | None) -> int:
    if seed is None:
        return 0
    if seed not in run.seeds:
        raise ConfigError(
            f"--seed {seed} is not a seed of this run; its seeds are "
            + ", ".join(str(s) for s in run.seeds)
        )
    return run.seeds.index(seed)


def evaluate_run(
    run, seed: int | None = None, episodes: int = 20, max_steps: int | None = None
) -> np.ndarray:
    """Greedy returns of a (loaded) run in ``gymnasium.make(run.config.env)``, or in its
    JAX environment where Gymnasium has no such task (``gym_eval.evaluate``).

    ``seed=None``: every seed of the run, returns ``[seeds, episodes]``; a seed: that seed
    only, returns ``[episodes]``. Episode ``j`` of seed ``s`` starts from Gymnasium seed
    ``rlsweep.envs.gym_eval.eval_seed(s, j)``, as in the evaluation after training.
    ``max_steps`` cuts episodes short (default: the environment's own time limit).
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"--episodes {episodes!r} is out of range; must be >= 1")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
        raise ConfigError(f"--max-steps {max_steps!r} is out of range; must be >= 1")
    seeds = list(run.seeds) if seed is None else [run.seeds[_seed_index(run, seed)]]
    policies = [run.policy(s) for s in seeds]  # in the environment's action labels

    def act(obs: np.ndarray) -> np.ndarray:  # [M, N, obs_dim] -> [M, N]
        return np.stack([np.asarray(p(o)) for p, o in zip(policies, obs)])

    returns = evaluate(run.config.env, act, seeds, episodes, max_steps=max_steps)
    return returns if seed is None else returns[0]


def check_video_path(path: str | Path) -> Path:
    """Refuse (one-line ConfigError) a video file name whose format rlsweep cannot write:
    the suffix must be .gif or .mp4, and an MP4 needs imageio and imageio-ffmpeg. Call it
    before any work, so a bad ``--video`` fails at once."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_FORMATS:
        raise ConfigError(
            f"--video {str(path)!r}: the file name must end in .gif or .mp4 (the format)"
        )
    if path.suffix.lower() == ".mp4":
        try:
            import imageio  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ConfigError(
                f"writing an MP4 needs imageio and imageio-ffmpeg: {VIDEO_EXTRA} (or write a .gif)"
            ) from None
    return path


def _render(env, env_id: str) -> np.ndarray:

    try:
        frame = env.render()
    except gymnasium.error.DependencyNotInstalled as e:
        raise ConfigError(
            f"rendering env={env_id!r} needs a package that is not installed ({str(e).strip()}); "
            f"{VIDEO_EXTRA} brings pygame for the classic-control tasks"
        ) from None
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[-1] not in (3, 4):
        raise ConfigError(f"env={env_id!r} does not render rgb_array frames; cannot record a video")
    return np.ascontiguousarray(frame[..., :3], dtype=np.uint8)


def render_episode(
    run, seed: int | None = None, max_steps: int | None = None
) -> tuple[list[np.ndarray], float]:
    """The frames of one greedy episode (the first evaluation episode of ``seed``): the
    reset frame and one after every step, so ``steps + 1`` frames. Returns (frames, fps)."""

    if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
        raise ConfigError(f"--max-steps {max_steps!r} is out of range; must be >= 1")
    s = run.seeds[_seed_index(run, seed)]
    policy = run.policy(s)
    env_id = run.config.env
    if not has_gymnasium_twin(env_id):
        raise ConfigError(
            f"env={env_id!r} is a JAX environment with no Gymnasium twin to render; "
            "--video needs a Gymnasium task"
        )
    # pygame renders off-screen; keep it from looking for a display or a sound card
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        env = gymnasium.make(env_id, render_mode="rgb_array")
    except Exception as e:
        raise ConfigError(f"env={env_id!r} cannot be created for rendering: {e}") from None
    try:
        fps = float(env.metadata.get("render_fps") or 30)
        obs, _ = env.reset(seed=eval_seed(s, 0))
        frames = [_render(env, env_id)]
        steps = 0
        while True:
            obs, _, term, trunc, _ = env.step(policy(np.asarray(obs, np.float32).reshape(-1)))
            steps += 1
            frames.append(_render(env, env_id))
            if term or trunc or (max_steps is not None and steps >= max_steps):
                break
    finally:
        env.close()
    return frames, fps


def gif_frame_ms(fps: float) -> int:
    """GIF frame duration in ms: GIF counts hundredths of a second, and viewers play
    anything under 20 ms slowly, so 1000/fps rounded to 10 ms, at least 20 ms."""
    return max(20, int(round(100.0 / fps)) * 10)


def write_gif(frames: list[np.ndarray], path: str | Path, fps: float) -> None:
    """Write an animated GIF atomically. Consecutive identical frames are merged by the
    encoder into one frame shown for their summed duration, so the play time is always
    ``len(frames) * gif_frame_ms(fps)``."""
    from PIL import Image  # video only: Pillow loads when a GIF is written

    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=gif_frame_ms(fps),
        loop=0,
    )
    atomic_write(Path(path), buf.getvalue())


def write_mp4(frames: list[np.ndarray], path: str | Path, fps: float) -> None:
    """Write an H.264 MP4 (imageio + imageio-ffmpeg) atomically."""
    try:
        import imageio.v2 as imageio  # video only, as write_gif
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio's writer needs)
    except ImportError:
        raise ConfigError(
            f"writing an MP4 needs imageio and imageio-ffmpeg: {VIDEO_EXTRA} (or write a .gif)"
        ) from None
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2  # yuv420p needs even sides
    with atomic_path(path, suffix=".mp4") as tmp, warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with subprocess (fork + exec at once): harmless,
        # but Python warns about fork() in a process that has JAX's threads
        warnings.filterwarnings("ignore", message=".*os.fork", category=RuntimeWarning)
        _write_frames(imageio, tmp, frames, fps, (h, w), (ph, pw))


def _write_frames(imageio, tmp: str, frames, fps: float, size, padded) -> None:
    (h, w), (ph, pw) = size, padded
    writer = imageio.get_writer(
        tmp,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=1,
        ffmpeg_log_level="error",
    )
    try:
        for f in frames:
            if (ph, pw) != (h, w):
                f = np.pad(f, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge")
            writer.append_data(f)
    finally:
        writer.close()


def record_video(run, seed: int | None, path: str | Path, max_steps: int | None = None) -> int:
    """Render one greedy episode of ``seed`` (``None``: the run's first seed) to ``path``
    (``.gif`` or ``.mp4``, by its suffix). Returns the number of frames (steps + 1)."""
    path = check_video_path(path)
    frames, fps = render_episode(run, seed, max_steps)
    if path.suffix.lower() == ".gif":
        write_gif(frames, path, fps)
    else:
        write_mp4(frames, path, fps)
    return len(frames)
