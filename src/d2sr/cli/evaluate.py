"""`d2sr evaluate RUN_DIR`: deterministic test episodes of a run's checkpoint, on this machine,
with no Zenoh and no services; the success rate with its 95 % Wilson interval, the mean final
distance, `evaluation.json` and optionally a GIF/MP4 of the first episodes.

The policy and the episode loop are the actor workers' own (`d2sr.actor.policy.Policy`,
`d2sr.actor.worker.collect_episode`), fed the checkpoint's actor and normaliser statistics
through the same `PolicyWeights` message the learner broadcasts, so they pass the same checks.

A run directory with no checkpoint.pt but a shipped `policy.pt` (`d2sr.core.shipped_policy`)
is evaluated from that file, through the same path: the same seeds give the same numbers. What
a path names is resolved by `run_dir.locate_policy`, as `d2sr.load_policy` and `d2sr export`
resolve it: a run directory, its checkpoint.pt or policy.pt, or a policy file of another name.

`--ship` writes policy.pt from the checkpoint it evaluates. It is a flag rather than a file
written on every evaluation because evaluate otherwise writes only its JSON (and with --out
leaves the run directory untouched), and because shipping is a deliberate act: the file
written is the very policy this evaluation measured, read from checkpoint.pt once.

An evaluation never replaces an earlier one unasked: where RUN_DIR/evaluation.json (or --out)
exists, evaluate refuses before any episode runs unless --overwrite says to replace it, so a
quick check cannot overwrite a run's shipped 100-episode result.

`--policy zero|random --env ENV` measures the floor a trained policy must beat: all-zero or
uniformly random actions on the same fresh episode seeds, with no run directory.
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
from typing import TYPE_CHECKING, Annotated, Any, Literal, NoReturn

import gymnasium as gym
import numpy as np
import tyro

from d2sr.core import atomic_file, tracking
from d2sr.core import run_dir as run_files
from d2sr.core.config import ConfigError, EnvId, LogLevel, parse_command
from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.logs import one_line, setup_logging
from d2sr.core.run_dir import CONFIG_FILE, EVALUATION_FILE, POLICY_FILE, PolicyFile

if TYPE_CHECKING:
    from collections.abc import Callable

    from d2sr.actor.policy import Policy
    from d2sr.core.shipped_policy import ShippedPolicy

log = logging.getLogger("d2sr.evaluate")

PROG = "d2sr evaluate"
RESULT_FILE = EVALUATION_FILE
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
ACTION_STREAM = 0x72616E64
"""Mixed into each episode's seed ("rand" in ASCII) for the random policy's actions."""

PolicyChoice = Literal["run", "checkpoint", "shipped", "zero", "random"]
EnvChoice = Annotated[
    EnvId | None,
    tyro.constructors.PrimitiveConstructorSpec(
        nargs=1,
        metavar="{" + ",".join(ENVS) + "}",
        instance_from_str=lambda args: args[0],
        is_instance=lambda value: value is None or value in ENVS,
        str_from_instance=lambda value: [str(value)],
        choices=tuple(ENVS),
    ),
]
"""--env: the envs in their table's order, and no 'None' among them (tyro lists an optional
Literal's choices as an unordered set, None included)."""
BASELINES = ("zero", "random")
"""The policies that need no run: the floor a trained one must beat."""


class EvaluateError(RuntimeError):
    """A problem found before any episode runs: message for the user, exit status 2."""


@dataclass
class EvaluateConfig:
    """Evaluate a run's checkpoint.pt: deterministic test episodes on fresh env seeds, no Zenoh.

    The actor acts without exploration noise on observations and goals normalised with the
    checkpoint's statistics (the run's observation noise, if any, is applied as the actors'
    test episodes do). Prints the success rate (is_success at the last step) with its 95 %
    Wilson score interval and the mean final achieved-goal to goal distance; writes the same
    numbers as JSON to RUN_DIR/evaluation.json (or --out), and refuses to replace one that
    exists unless --overwrite. A run directory with policy.pt and no checkpoint.pt (a shipped
    policy, written by --ship) is evaluated from policy.pt; RUN_DIR/checkpoint.pt or
    RUN_DIR/policy.pt names the file, and a file written by d2sr export is evaluated as it is.
    --policy zero|random --env ENV evaluates the floor (all-zero or random actions) on the
    same episode seeds, with no run directory.

    Examples:
      d2sr evaluate runs/reach
      d2sr evaluate runs/reach/policy.pt --episodes 10 --out check.json
      d2sr evaluate runs/push --episodes 500 --seed 1 --json --out push-500.json
      d2sr evaluate runs/push --video push.gif --video-episodes 2
      d2sr evaluate runs/push --ship
      d2sr evaluate --policy zero --env FetchPush-v4 --episodes 1000
    """

    run_dir: Annotated[tyro.conf.Positional[Path | None], tyro.conf.arg(metavar="[RUN_DIR]")] = None
    """Run directory (with checkpoint.pt and config.yaml, or a shipped policy.pt), its checkpoint.pt or policy.pt, a policy file, or a file written by d2sr export; none with --policy zero|random."""
    policy: PolicyChoice = "run"
    """Who acts. run: RUN_DIR's checkpoint.pt, or its policy.pt where it has no checkpoint; checkpoint or shipped: that file of RUN_DIR; zero: all-zero actions; random: uniform actions in [-1, 1] from a generator seeded by each episode's seed. zero and random need --env and take no RUN_DIR."""
    ship: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Also write RUN_DIR/policy.pt from the evaluated checkpoint: the actor and normalisers only (under 1 MB), a file torch.load(weights_only=True) reads and d2sr evaluate evaluates."""
    episodes: int = 100
    """Test episodes to run."""
    seed: int = 0
    """Seed of the episode seeds. They come from their own stream and lie in [2**31, 2**32), while training and the learner's test episodes draw theirs from [0, 2**31): no episode here was ever trained or tested on. The same seed gives the same episodes."""
    env: EnvChoice = None
    """The env of --policy zero|random; otherwise the expected env, an error if the run's policy is of another."""
    json: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Print one JSON object (for scripts) instead of the summary line."""
    out: Path | None = None
    """Where the JSON is written (default: RUN_DIR/evaluation.json, which report tools read). --policy zero|random, an exported file and a policy file not named policy.pt have no run directory: their JSON is written only here, if given, and printed with --json."""
    overwrite: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Replace the JSON file where it exists already. Without it evaluate refuses, before any episode runs, rather than destroy an earlier evaluation."""
    video: Path | None = None
    """Render the first episodes into this .gif or .mp4 (MuJoCo offscreen; MUJOCO_GL=egl unless set)."""
    video_episodes: int = 3
    """Episodes in the video (the first ones of the evaluation, at most --episodes)."""
    log_level: LogLevel = "warning"
    """Logging level (info: progress on stderr)."""

    @property
    def source(self) -> str:
        """The policy that acts: checkpoint, shipped, exported, zero or random (run: resolved by
        the path's files, as `policy_file` finds them)."""
        if self.policy in BASELINES:
            return self.policy
        if self.run_dir is not None and is_exported(self.run_dir):
            return "exported"
        return self.policy_file().kind

    def policy_file(self) -> PolicyFile:
        """The checkpoint or policy file RUN_DIR names (`run_dir.locate_policy`, --policy picking
        a run directory's file); ValueError naming the problem."""
        assert self.run_dir is not None
        prefer = self.policy if self.policy in ("checkpoint", "shipped") else "run"
        return run_files.locate_policy(self.run_dir, prefer)  # type: ignore[arg-type]

    @property
    def result_path(self) -> Path | None:
        """Where the JSON goes: --out, else the run directory's evaluation.json; None for a
        baseline, an exported file or a policy file of no run without --out."""
        if self.out is not None or self.source in (*BASELINES, "exported"):
            return self.out
        run_dir = self.policy_file().run_dir
        return None if run_dir is None else run_dir / RESULT_FILE

    def validate(self) -> None:
        if self.policy in BASELINES:
            if self.run_dir is not None:
                raise ConfigError(
                    f"--policy {self.policy} takes no run directory (got {self.run_dir}): "
                    f"it needs only --env, and writes its JSON to --out, never into a run's evaluation.json"
                )
            if self.env is None:
                raise ConfigError(f"--policy {self.policy} needs --env ENV (one of {', '.join(ENVS)})")
            if self.ship:
                raise ConfigError(f"--ship writes a run's checkpoint to policy.pt: not with --policy {self.policy}")
        elif self.run_dir is None:
            raise ConfigError(
                "give a run directory: d2sr evaluate RUN_DIR (or --policy zero|random --env ENV for the floor)"
            )
        elif is_exported(self.run_dir):
            if self.ship or self.policy != "run":
                raise ConfigError(f"{self.run_dir}: an exported policy is evaluated as it is (no --ship or --policy)")
        else:
            self._validate_policy_file(self.run_dir)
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
        result = self.result_path
        if result is not None and result.exists() and not self.overwrite:
            raise ConfigError(
                f"{result} exists{_held(result)}: --out FILE writes this evaluation elsewhere, --overwrite replaces it"
            )

    def _validate_policy_file(self, path: Path) -> None:
        if path.is_file() and self.policy != "run":
            raise ConfigError(f"--policy {self.policy} picks a file of a run directory: not with the file {path}")
        try:
            file = self.policy_file()
        except ValueError as err:
            raise ConfigError(str(err)) from None
        if self.ship:
            if file.kind != "checkpoint":
                if self.policy == "shipped":
                    why = "--policy shipped"
                elif path.is_file():
                    why = f"{path} is a policy file"
                else:
                    why = f"{path} has no checkpoint.pt"
                raise ConfigError(f"--ship writes {POLICY_FILE} from checkpoint.pt: not possible, {why}")
            assert file.run_dir is not None  # a checkpoint's folder is its run's
            if not os.access(file.run_dir, os.W_OK):
                raise ConfigError(f"--ship: cannot write {POLICY_FILE} into {file.run_dir} (no write permission)")


def _held(path: Path) -> str:
    """What an existing evaluation holds, for the message refusing to replace it ('' if unreadable)."""
    try:
        data = run_files.read_json(path) or {}
    except ValueError:
        return ""
    episodes, seed, success = data.get("episodes"), data.get("evaluation_seed"), data.get("success_rate")
    if not isinstance(episodes, int) or not isinstance(success, int | float):
        return ""
    return f" ({episodes} episodes{'' if seed is None else f', seed {seed}'}, success {success:.3f})"


@dataclass(frozen=True)
class Loaded:
    """What evaluation needs: the env and who acts in it."""

    spec: EnvSpec
    source: str
    """checkpoint, shipped, zero or random."""
    obs_noise: float
    policy: Policy | None = None
    """The worker's policy (None for zero and random)."""
    shipped: ShippedPolicy | None = None
    """The policy's contents, as policy.pt holds them (None for zero and random)."""
    exported: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    """An exported file's batched act (d2sr export), None otherwise."""
    exported_meta: dict[str, str] | None = None
    """Its metadata: env, method, progress."""
    run_dir: Path | None = None
    """The run the policy is of (its config.yaml names the run's seed; --ship writes into it)."""

    @property
    def method(self) -> str | None:
        if self.exported_meta is not None:
            return self.exported_meta.get("method")
        return self.shipped.method if self.shipped is not None else None

    @property
    def epoch(self) -> int | None:
        if self.exported_meta is not None:
            return int(self.exported_meta.get("epoch", 0))
        return self.shipped.epoch if self.shipped is not None else None

    @property
    def env_steps(self) -> int | None:
        if self.exported_meta is not None:
            return int(self.exported_meta.get("env_steps", 0))
        return self.shipped.env_steps if self.shipped is not None else None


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


def load_run(cfg: EvaluateConfig) -> Loaded:
    """Who acts: the run's policy (checkpoint.pt or policy.pt) as a worker would hold it, or a
    baseline; EvaluateError naming the problem."""
    source = cfg.source
    if source in BASELINES:
        assert cfg.env is not None  # validate() made sure
        return Loaded(ENVS[cfg.env], source, obs_noise=0.0)
    assert cfg.run_dir is not None
    if source == "exported":
        from d2sr.cli.export import runner

        try:
            act, meta = runner(cfg.run_dir)
        except ValueError as err:
            raise EvaluateError(str(err)) from None
        if cfg.env is not None and meta["env_id"] != cfg.env:
            raise EvaluateError(f"{cfg.run_dir}: the exported policy is of {meta['env_id']}, not --env {cfg.env}")
        return Loaded(ENVS[meta["env_id"]], source, float(meta.get("obs_noise", 0.0)), exported=act, exported_meta=meta)
    from d2sr.core.shipped_policy import ShippedPolicyError, read_policy  # torch: only to load

    try:
        file = cfg.policy_file()
        shipped = read_policy(file)
    except (ValueError, ShippedPolicyError) as err:
        raise EvaluateError(str(err)) from None
    if cfg.env is not None and shipped.env_id != cfg.env:
        raise EvaluateError(f"{file.path}: the {file.what} is of {shipped.env_id}, not --env {cfg.env}")
    policy = worker_policy(shipped, file.path, file.what, np.random.default_rng(cfg.seed))
    return Loaded(ENVS[shipped.env_id], file.kind, shipped.obs_noise, policy, shipped, run_dir=file.run_dir)


def worker_policy(shipped: ShippedPolicy, path: Path, what: str, rng: np.random.Generator) -> Policy:
    """The actor worker's Policy holding `shipped`, fed through the PolicyWeights message the
    learner broadcasts and checked as broadcast weights are (shapes, NaN/inf, phase)."""
    from d2sr.actor.policy import Exploration, Policy, WeightsError
    from d2sr.core import codec
    from d2sr.core.networks import Actor, actor_to_proto
    from d2sr.v1.learner_pb2 import NormalizerState, PolicyWeights

    spec = ENVS[shipped.env_id]
    try:
        actor = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, shipped.hidden_sizes)
        actor.load_state_dict(shipped.actor)
        weights = PolicyWeights(
            run=shipped.run, env_id=spec.env_id, version=max(1, shipped.weights_version), phase=shipped.phase
        )
        actor_to_proto(actor, weights)
        for field, stats in (
            (weights.observation_normalizer, shipped.obs_norm),
            (weights.goal_normalizer, shipped.goal_norm),
        ):
            field.CopyFrom(NormalizerState(count=stats.count, clip=stats.clip))
            codec.encode(stats.mean.numpy(), field.mean)
            codec.encode(stats.std.numpy(), field.std)
        policy = Policy(spec, weights.run, Exploration(0.0, 0.0), rng)
        policy.offer(weights.SerializeToString())
        policy.commit()
    except (KeyError, TypeError, ValueError, RuntimeError, WeightsError) as err:
        raise EvaluateError(f"{path}: corrupt {what} ({one_line(err)})") from None
    return policy


def actor_of(loaded: Loaded, episode_seed: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """`act(observation, goal)` for one episode: the policy's deterministic action, zeros, or
    uniform random actions from a generator seeded by the episode's seed."""
    act_dim = loaded.spec.act_dim
    if loaded.source == "zero":
        zeros = np.zeros(act_dim, np.float32)
        return lambda obs, goal: zeros
    if loaded.source == "random":
        rng = np.random.default_rng(np.random.SeedSequence([episode_seed, ACTION_STREAM]))
        return lambda obs, goal: rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
    if loaded.exported is not None:
        exported = loaded.exported
        return lambda obs, goal: exported(obs[None], goal[None])[0]
    policy = loaded.policy
    assert policy is not None
    return lambda obs, goal: policy.act(obs, goal, deterministic=True)


EXPORTED = (".onnx", ".ts.pt")
"""The files d2sr export writes, by name ending."""


def is_exported(path: Path) -> bool:
    return Path(path).is_file() and Path(path).name.endswith(EXPORTED)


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


def evaluate_policy(cfg: EvaluateConfig, loaded: Loaded, env: gym.Env) -> dict[str, Any]:
    """Run the episodes; the result as the JSON object written to evaluation.json."""
    from d2sr.core.rollout import collect_episode

    video_episodes = min(cfg.video_episodes, cfg.episodes) if cfg.video is not None else 0
    successes, distances = 0, []
    for i, seed in enumerate(episode_seeds(cfg.seed, cfg.episodes)):
        if isinstance(env, FrameRecorder):
            env.recording = i < video_episodes
        act = actor_of(loaded, seed)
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
        "policy": loaded.source,
        "method": loaded.method,
        "epoch": loaded.epoch,
        "env_steps": loaded.env_steps,
        "evaluation_seed": cfg.seed,  # of these episodes, not of the run's training
        "run_seed": _run_seed(loaded.run_dir),
        "obs_noise": loaded.obs_noise,
    }


def _run_seed(run_dir: Path | None) -> int | None:
    """The seed the run trained with (its config.yaml), if there is one to read."""
    if run_dir is None or not (run_dir / CONFIG_FILE).is_file():
        return None
    seed = (run_files.read_config(run_dir).get("train") or {}).get("seed")
    return seed if isinstance(seed, int) else None


def summary(result: dict[str, Any]) -> str:
    low, high = result["ci95"]
    if result["policy"] in BASELINES:
        who = f"{result['env_id']} {result['policy']} policy"
    else:
        who = f"{result['env_id']} {result['method']}, epoch {result['epoch']} ({result['env_steps']:,} env steps)"
        who += f", {POLICY_FILE}" if result["policy"] == "shipped" else ""
    return (
        f"{who}: "
        f"success {result['success_rate']:.3f} ({result['successes']}/{result['episodes']}), "
        f"95% CI [{low:.3f}, {high:.3f}]; mean final distance {result['mean_final_distance']:.4f}"
    )


def fail(message: str) -> NoReturn:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(EvaluateConfig, argv, prog=PROG)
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
        result = evaluate_policy(cfg, loaded, env)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; nothing written", file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        env.close()
    result_path = cfg.result_path
    written = [str(p) for p in (result_path, cfg.video) if p is not None]
    if result_path is not None:
        run_files.write_json(result_path, result)
        if loaded.run_dir is not None and result_path == loaded.run_dir / EVALUATION_FILE:
            tracking.track_evaluation(loaded.run_dir)  # a run trained with --track gets it too
    if cfg.ship:
        assert loaded.run_dir is not None and loaded.shipped is not None
        from d2sr.core.shipped_policy import write_policy

        write_policy(loaded.run_dir / POLICY_FILE, loaded.shipped)  # the weights just evaluated
        written.insert(1, str(loaded.run_dir / POLICY_FILE))
    if cfg.json:
        print(json.dumps(result))
    else:
        print(summary(result))
        if written:
            print("wrote " + (", ".join(written[:-1]) + " and " if len(written) > 1 else "") + written[-1])
