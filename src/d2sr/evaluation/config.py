"""What `d2sr evaluate` evaluates, and how: `EvaluateConfig`, checked before any episode runs
(which file acts, where the result goes, that no earlier evaluation is replaced unasked)."""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from d2sr.core import run_dir as run_files
from d2sr.core.config import ConfigError, EnvId, LogLevel
from d2sr.core.envs import ENVS
from d2sr.core.run_dir import EVALUATION_FILE, POLICY_FILE, PolicyFile
from d2sr.export.formats import is_exported

RESULT_FILE = EVALUATION_FILE


VIDEO_SUFFIXES = (".gif", ".mp4")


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
