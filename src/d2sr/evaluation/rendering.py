"""The env an evaluation runs in: with a video, one that renders a frame after the reset and
after every step (MuJoCo offscreen), its first frame drawn before any episode so that a missing
GL backend is named at once; and the GIF or MP4 written from the frames."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from d2sr.core import atomic_file
from d2sr.core.envs import EnvSpec
from d2sr.evaluation.config import EvaluateError

VIDEO_SIZE = (320, 240)  # width, height: both multiples of 16, as H.264 wants


VIDEO_FPS = 25  # the Fetch envs step 0.04 s of simulated time: real time


GL_BACKENDS = {
    "egl": "headless, GPU or Mesa EGL",
    "osmesa": "software, needs libOSMesa",
    "glfw": "needs a display",
}
"""MuJoCo's offscreen GL backends, suggested when rendering fails."""


class FrameRecorder(gym.Wrapper):
    """Wraps an env made with render_mode="rgb_array": while `recording`, keeps a frame after
    the reset and after every step, with a progress bar along the bottom (green once the step
    succeeds). The bar also makes every frame distinct, so a GIF writer cannot merge them."""

    def __init__(self, env: gym.Env, steps: int) -> None:
        super().__init__(env)
        self.steps = steps
        self.recording = False
        self.frames: list[np.ndarray] = []
        self._t = 0

    def reset(self, **kwargs: Any) -> Any:
        out = super().reset(**kwargs)
        self._t = 0
        if self.recording:
            self._grab(success=False)
        return out

    def step(self, action: np.ndarray) -> Any:
        out = super().step(action)
        self._t += 1
        if self.recording:
            self._grab(success=bool(out[4].get("is_success", 0.0)))
        return out

    def _grab(self, success: bool) -> None:
        frame = np.array(self.env.render(), np.uint8)
        width = round(frame.shape[1] * self._t / self.steps)
        frame[-4:, :] = (40, 40, 40)
        frame[-4:, :width] = (60, 200, 60) if success else (230, 230, 230)
        self.frames.append(frame)


def _gl_error(err: BaseException, caught: list[warnings.WarningMessage], rendering: bool) -> EvaluateError:
    backend = os.environ.get("MUJOCO_GL", "") or "(unset)"
    # GLFW says why (no DISPLAY) only in a warning; the exception itself is generic.
    details = [str(err).strip(), *(str(w.message).strip() for w in caught[:1])]
    reason = "; ".join(d.splitlines()[0] for d in details if d)
    what = "render" if rendering else "load MuJoCo"
    others = "; ".join(f"MUJOCO_GL={name} ({why})" for name, why in GL_BACKENDS.items() if name != backend)
    return EvaluateError(f"cannot {what} with MUJOCO_GL={backend} ({type(err).__name__}: {reason}); try {others}")


def make_env(spec: EnvSpec, video: bool) -> gym.Env:
    """The env of the run; with `video`, a rendering one whose first frame is drawn now, so a
    missing GL backend is reported before any episode runs."""
    from d2sr.core.envs import make_env as make_fetch_env

    with warnings.catch_warnings(record=True) as caught:
        try:
            if not video:
                env = make_fetch_env(spec.env_id)
            else:
                width, height = VIDEO_SIZE
                env = FrameRecorder(
                    make_fetch_env(spec.env_id, render_mode="rgb_array", width=width, height=height),
                    spec.episode_steps,
                )
                env.reset(seed=0)
                env.render()
        except Exception as err:  # mujoco, GLFW and PyOpenGL raise ImportError, RuntimeError, AttributeError, ...
            raise _gl_error(err, caught, video) from None
    for w in caught:  # held back only to be folded into the one-line error; shown as usual otherwise
        warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    return env


def write_video(path: Path, frames: list[np.ndarray]) -> None:
    """Frames into a looping GIF or an H.264 (yuv420p) MP4, both of which browsers play."""
    import imageio.v3 as iio

    with atomic_file.replacing(path) as tmp:
        if path.suffix.lower() == ".gif":
            iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000 / VIDEO_FPS, loop=0)
        else:
            iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=VIDEO_FPS, codec="libx264", pixelformat="yuv420p")
