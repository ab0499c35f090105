"""`d2sr evaluate RUN_DIR`: deterministic test episodes of a run's checkpoint, on this machine,
with no Zenoh and no services; the success rate with its 95 % Wilson interval, the mean final
distance, `evaluation.json` and optionally a GIF/MP4 of the first episodes.

The policy and the episode loop are the actor workers' own (`d2sr.actor.policy.Policy`,
`d2sr.actor.worker.collect_episode`), fed the checkpoint's actor and normaliser statistics
through the same `PolicyWeights` message the learner broadcasts, so they pass the same checks.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, NoReturn

import gymnasium as gym
import numpy as np
import tyro
import yaml

from d2sr.cli.args import positional
from d2sr.core.config import ConfigError, EnvId, LogLevel, ServiceConfig, parse_args
from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.logs import setup_logging
from d2sr.learner import checkpoint

if TYPE_CHECKING:
    from d2sr.actor.policy import Policy

log = logging.getLogger("d2sr.evaluate")

PROG = "d2sr evaluate"
CHECKPOINT = checkpoint.FILENAME
CONFIG_FILE = "config.yaml"
RESULT_FILE = "evaluation.json"
VIDEO_SUFFIXES = (".gif", ".mp4")
VIDEO_SIZE = (320, 240)  # width, height: both multiples of 16, as H.264 wants
VIDEO_FPS = 25  # the Fetch envs step 0.04 s of simulated time: real time
GL_BACKENDS = {
    "egl": "headless, GPU or Mesa EGL",
    "osmesa": "software, needs libOSMesa",
    "glfw": "needs a display",
}
"""MuJoCo's offscreen GL backends, suggested when rendering fails."""
Z95 = 1.959963984540054
SEED_STREAM = 0x6576616C
"""Mixed into the SeedSequence ("eval" in ASCII) so this stream is not the one any service spawns."""
SEED_BASE = 2**31
"""Workers draw every training and test episode seed from [0, 2**31); ours lie in [2**31, 2**32)."""


class EvaluateError(RuntimeError):
    """A problem found before any episode runs: message for the user, exit status 2."""


@dataclass
class EvaluateConfig(ServiceConfig):
    """Evaluate a run's checkpoint.pt: deterministic test episodes on fresh env seeds, no Zenoh.

    The actor acts without exploration noise on observations and goals normalised with the
    checkpoint's statistics (the run's observation noise, if any, is applied as the actors'
    test episodes do). Prints the success rate (is_success at the last step) with its 95 %
    Wilson score interval and the mean final achieved-goal to goal distance; writes the same
    numbers as JSON to RUN_DIR/evaluation.json (or --out).

    Examples:
      d2sr evaluate runs/reach
      d2sr evaluate runs/push --episodes 500 --seed 1 --json
      d2sr evaluate runs/push --video push.gif --video-episodes 2
    """

    # The transport settings every service shares mean nothing here: hidden from --help.
    run: tyro.conf.Suppress[str] = "default"
    profile: tyro.conf.Suppress[str] = "paper"  # type: ignore[assignment]
    config: tyro.conf.Suppress[Path | None] = None
    zenoh_config: tyro.conf.Suppress[Path | None] = None
    mode: tyro.conf.Suppress[str | None] = None  # type: ignore[assignment]
    connect: tyro.conf.Suppress[tuple[str, ...]] = ()
    listen: tyro.conf.Suppress[tuple[str, ...]] = ()
    no_multicast: tyro.conf.Suppress[bool] = False
    section: ClassVar[str] = "common"

    run_dir: Path | None = None
    """Run directory (with checkpoint.pt and config.yaml), given as the first argument."""
    episodes: int = 100
    """Test episodes to run."""
    seed: int = 0
    """Seed of the episode seeds. They come from their own stream and lie in [2**31, 2**32), while training and the learner's test episodes draw theirs from [0, 2**31): no episode here was ever trained or tested on. The same seed gives the same episodes."""
    env: EnvId | None = None
    """Expected env id; an error if the checkpoint is of another env."""
    json: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Print one JSON object (for scripts) instead of the summary line."""
    out: Path | None = None
    """Where the JSON is always written (default: RUN_DIR/evaluation.json, which report tools read)."""
    video: Path | None = None
    """Render the first episodes into this .gif or .mp4 (MuJoCo offscreen; MUJOCO_GL=egl unless set)."""
    video_episodes: int = 3
    """Episodes in the video (the first ones of the evaluation, at most --episodes)."""
    log_level: LogLevel = "warning"
    """Logging level (info: progress on stderr)."""

    @property
    def result_path(self) -> Path:
        assert self.run_dir is not None
        return self.out if self.out is not None else self.run_dir / RESULT_FILE

    def validate(self) -> None:
        if self.run_dir is None:
            raise ConfigError("give a run directory: d2sr evaluate RUN_DIR")
        for name in (CHECKPOINT, CONFIG_FILE):
            if not (self.run_dir / name).is_file():
                raise ConfigError(f"{self.run_dir}: no {name} (not a d2sr run directory)")
        if self.episodes <= 0:
            raise ConfigError(f"--episodes must be > 0, got {self.episodes}")
        if self.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {self.seed}")
        if self.video is not None:
            if self.video.suffix.lower() not in VIDEO_SUFFIXES:
                raise ConfigError(f"--video {self.video}: the file must end in .gif or .mp4")
            if self.video_episodes <= 0:
                raise ConfigError(f"--video-episodes must be > 0, got {self.video_episodes}")
            if self.video.suffix.lower() == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
                raise ConfigError("--video FILE.mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg)")
        for flag, path in (("--out", self.out), ("--video", self.video)):
            if path is not None and not path.parent.is_dir():
                raise ConfigError(f"{flag} {path}: no directory {path.parent}")


@dataclass(frozen=True)
class Loaded:
    """What evaluation needs from a run directory."""

    spec: EnvSpec
    method: str
    epoch: int
    env_steps: int
    obs_noise: float
    policy: Policy


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (sensible at 0 and n successes)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def episode_seeds(seed: int, n: int) -> list[int]:
    """`n` distinct env seeds in [2**31, 2**32), from a stream of their own. Drawn one by one,
    so the first k of them do not depend on n: more episodes extend an evaluation."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, SEED_STREAM]))
    seeds: dict[int, None] = {}  # insertion-ordered set
    while len(seeds) < n:
        seeds.setdefault(SEED_BASE + int(rng.integers(SEED_BASE)), None)
    return list(seeds)


def _one_line(err: BaseException, limit: int = 300) -> str:
    """`Type: message` on one line (torch's state-dict errors span several)."""
    text = " ".join(f"{type(err).__name__}: {err}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_run(cfg: EvaluateConfig) -> Loaded:
    """The checkpoint's policy, as a worker would hold it; EvaluateError naming the problem."""

    from d2sr.actor.policy import Exploration, Policy, WeightsError
    from d2sr.core.networks import Actor, actor_to_proto
    from d2sr.core.normalizer import Normalizer
    from d2sr.v1.learner_pb2 import PolicyWeights

    assert cfg.run_dir is not None
    path = checkpoint.path_in(cfg.run_dir)
    try:
        state = checkpoint.load(path)
    except checkpoint.CheckpointError as err:
        raise EvaluateError(str(err)) from None
    env_id = state.get("env_id")
    if env_id not in ENVS:
        raise EvaluateError(f"{path}: corrupt checkpoint, unknown env {env_id!r}")
    if cfg.env is not None and env_id != cfg.env:
        raise EvaluateError(f"{path}: the checkpoint is of {env_id}, not --env {cfg.env}")
    spec = ENVS[env_id]
    try:
        run_config = yaml.safe_load((cfg.run_dir / CONFIG_FILE).read_text())
        obs_noise = float(((run_config or {}).get("actor") or {}).get("obs_noise", 0.0))
    except (OSError, yaml.YAMLError, AttributeError, TypeError, ValueError) as err:
        raise EvaluateError(f"{cfg.run_dir / CONFIG_FILE}: cannot read it ({_one_line(err)})") from None
    try:
        config, progress = state["config"], state["progress"]
        actor = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, [int(w) for w in config["hidden_sizes"]])
        actor.load_state_dict(state["td3"]["actor"])
        obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
        obs_norm.load_state_dict(state["obs_norm"])
        goal_norm.load_state_dict(state["goal_norm"])
        weights = PolicyWeights(
            run=str(config["run"]),
            env_id=env_id,
            version=max(1, int(progress["weights_version"])),
            phase=int(progress["phase"]),
        )
        actor_to_proto(actor, weights)
        weights.observation_normalizer.CopyFrom(obs_norm.to_proto())
        weights.goal_normalizer.CopyFrom(goal_norm.to_proto())
        # The worker's policy, checked as broadcast weights are (shapes, NaN/inf, phase).
        policy = Policy(spec, weights.run, Exploration(0.0, 0.0), np.random.default_rng(cfg.seed))
        policy.offer(weights.SerializeToString())
        policy.commit()
        epoch, env_steps = int(progress["epoch"]), int(progress["env_steps"])
        method = str(state["method"])
    except (KeyError, TypeError, ValueError, RuntimeError, WeightsError) as err:
        raise EvaluateError(f"{path}: corrupt checkpoint ({_one_line(err)})") from None
    return Loaded(spec, method, epoch, env_steps, obs_noise, policy)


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

    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    if path.suffix.lower() == ".gif":
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000 / VIDEO_FPS, loop=0)
    else:
        iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=VIDEO_FPS, codec="libx264", pixelformat="yuv420p")
    os.replace(tmp, path)


def evaluate(cfg: EvaluateConfig, loaded: Loaded, env: gym.Env) -> dict[str, Any]:
    """Run the episodes; the result as the JSON object written to evaluation.json."""
    from d2sr.actor.worker import collect_episode

    policy = loaded.policy

    def act(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return policy.act(obs, goal, deterministic=True)

    video_episodes = min(cfg.video_episodes, cfg.episodes) if cfg.video is not None else 0
    successes, distances = 0, []
    for i, seed in enumerate(episode_seeds(cfg.seed, cfg.episodes)):
        if isinstance(env, FrameRecorder):
            env.recording = i < video_episodes
        arrays = collect_episode(env, loaded.spec, act, seed=seed, obs_noise=loaded.obs_noise)
        assert arrays is not None  # no should_stop: an episode always completes
        successes += arrays.success
        distances.append(arrays.final_distance)
        log.info(
            "episode %d/%d (seed %d): success %d, final distance %.3f",
            i + 1,
            cfg.episodes,
            seed,
            arrays.success,
            arrays.final_distance,
        )
    if isinstance(env, FrameRecorder) and cfg.video is not None:
        write_video(cfg.video, env.frames)
        log.info("wrote %s: %d frames of %d episodes", cfg.video, len(env.frames), video_episodes)
    low, high = wilson_interval(successes, cfg.episodes)
    return {
        "episodes": cfg.episodes,
        "successes": successes,
        "success_rate": successes / cfg.episodes,
        "ci95": [low, high],
        "mean_final_distance": float(np.mean(distances)),
        "env_id": loaded.spec.env_id,
        "method": loaded.method,
        "epoch": loaded.epoch,
        "env_steps": loaded.env_steps,
        "seed": cfg.seed,
        "obs_noise": loaded.obs_noise,
    }


def write_json(path: Path, result: dict[str, Any]) -> None:
    """Atomically: a report command may read the file while a new evaluation writes it."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, path)


def summary(result: dict[str, Any]) -> str:
    low, high = result["ci95"]
    return (
        f"{result['env_id']} {result['method']}, epoch {result['epoch']} ({result['env_steps']:,} env steps): "
        f"success {result['success_rate']:.3f} ({result['successes']}/{result['episodes']}), "
        f"95% CI [{low:.3f}, {high:.3f}]; mean final distance {result['mean_final_distance']:.4f}"
    )


def fail(message: str) -> NoReturn:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(EvaluateConfig, positional(argv, "--run-dir"), prog=PROG, description=EvaluateConfig.__doc__)
    setup_logging(cfg.log_level)
    if cfg.video is not None:
        # Offscreen rendering without a display; mujoco reads it once, at import.
        os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        loaded = load_run(cfg)
        env = make_env(loaded.spec, video=cfg.video is not None)
    except EvaluateError as err:
        fail(str(err))
    import torch

    torch.set_num_threads(1)  # a 3 x 256 MLP on one observation: more threads only contend
    try:
        result = evaluate(cfg, loaded, env)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; nothing written", file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        env.close()
    write_json(cfg.result_path, result)
    if cfg.json:
        print(json.dumps(result))
    else:
        print(summary(result))
        print(f"wrote {cfg.result_path}" + (f" and {cfg.video}" if cfg.video is not None else ""))
