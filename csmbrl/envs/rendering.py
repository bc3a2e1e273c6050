"""Offscreen images of a run: frames from ``render_mode="rgb_array"`` to PNG files or a GIF.

MuJoCo's offscreen renderer needs an OpenGL backend but no screen: set ``MUJOCO_GL=egl``
(Mesa's EGL works without a GPU) or ``MUJOCO_GL=osmesa`` before MuJoCo is imported.
PNG and GIF are written with Pillow (a matplotlib dependency), no video codec needed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image

__all__ = ["record_run", "save_frames"]


def _check_frame(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"a frame must be an (H, W, 3) uint8 image, got {frame.shape} "
                         f"{frame.dtype}")
    return frame


def save_frames(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0
                ) -> list[Path]:
    """Write frames (H, W, 3) uint8: ``path`` ending in .gif -> one animated GIF at ``fps``;
    ending in .png -> one PNG per frame (``name_000.png``, ...); returns the files written."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to save")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    images = [Image.fromarray(_check_frame(f)) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        images[0].save(path, save_all=True, append_images=images[1:],
                       duration=int(round(1000 / fps)), loop=0)
        return [path]
    if path.suffix.lower() == ".png":
        if len(images) == 1:
            images[0].save(path)
            return [path]
        out = []
        for i, image in enumerate(images):
            p = path.with_name(f"{path.stem}_{i:03d}.png")
            image.save(p)
            out.append(p)
        return out
    raise ValueError(f"unsupported image file type {path.suffix!r}: use .gif or .png")


def record_run(env: gym.Env, policy: Callable[[np.ndarray, dict], np.ndarray], n_steps: int,
               seed: int = 0, every: int = 1) -> tuple[list[np.ndarray], list[dict]]:
    """Reset with ``seed``, step ``policy(obs, info)`` n_steps times, render every ``every``-th
    state; returns (frames, infos). The env must have ``render_mode="rgb_array"``."""
    if env.render_mode != "rgb_array":
        raise ValueError("record_run needs an env made with render_mode='rgb_array'")
    if n_steps < 0 or every < 1:
        raise ValueError(f"need n_steps >= 0 and every >= 1, got {n_steps}, {every}")
    obs, info = env.reset(seed=seed)
    frames, infos = [env.render()], [info]
    for k in range(n_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        infos.append(info)
        if (k + 1) % every == 0:
            frames.append(env.render())
        if terminated or truncated:
            break
    return frames, infos
