"""A run's shipped policy: `policy.pt`, the acting part of a learner checkpoint and nothing else.

A plain dict of tensors and Python values (the actor's state dict, the observation and goal
normalisers' mean, std, count and clip, the hidden sizes, env id, method, run, epoch, env
steps, a format version), so `torch.load(path, weights_only=True)` reads it without running
any pickled code: a file to hand out. For FetchPush-v4 with the paper's 3 x 256 actor it is
about 0.6 MB (its checkpoint, with critics, targets and optimiser states, about 7 MB).

`d2sr evaluate RUN_DIR --ship` writes it; `d2sr evaluate` evaluates it where a run directory
has no checkpoint.pt. It also carries the run's test-time observation noise (config.yaml's
actor.obs_noise), so that policy.pt alone reproduces the checkpoint's evaluation. `FoldedPolicy`
is the same policy as one torch module, normalisers inside, which `d2sr export` writes out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import nn

from d2sr.core import atomic_file, checkpoint
from d2sr.core.envs import ENVS
from d2sr.core.networks import Actor, expected_shapes
from d2sr.core.normalizer import Normalizer
from d2sr.core.python_logging import one_line
from d2sr.core.run_dir import CONFIG_FILE, POLICY_FILE, PolicyFile

KIND = "d2sr-policy"
"""The file's `kind`: tells a policy file from any other dict of tensors."""
FORMAT = 1
"""The file's `format`: raised when its layout changes (older readers then refuse it by name)."""
KEYS = (
    "kind",
    "format",
    "env_id",
    "method",
    "run",
    "epoch",
    "env_steps",
    "weights_version",
    "phase",
    "hidden_sizes",
    "actor",
    "obs_norm",
    "goal_norm",
    "obs_noise",
)
NORM_KEYS = ("mean", "std", "count", "clip")


class ShippedPolicyError(RuntimeError):
    """A policy file (or the run files it is made from) that cannot be used; the message names it."""


@dataclass(frozen=True)
class NormStats:
    """A normaliser as the actors apply it: (x - mean) / std, clipped to [-clip, clip]."""

    mean: torch.Tensor
    """[dim] float32."""
    std: torch.Tensor
    """[dim] float32, already floored at the normaliser's eps."""
    count: int
    """Rows the statistics were computed from."""
    clip: float
    """Clip of the normalised values."""

    @classmethod
    def of(cls, norm: Normalizer) -> NormStats:
        return cls(torch.from_numpy(norm.mean.copy()), torch.from_numpy(norm.std.copy()), int(norm.count), norm.clip)

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "std": self.std, "count": self.count, "clip": self.clip}


@dataclass(frozen=True)
class ShippedPolicy:
    """What policy.pt holds."""

    env_id: str
    """Env the policy acts in (a key of d2sr.core.envs.ENVS)."""
    method: str
    """Training method of the run."""
    run: str
    """Run name."""
    epoch: int
    """Epochs trained when the checkpoint was saved."""
    env_steps: int
    """Env steps trained when the checkpoint was saved."""
    weights_version: int
    """Weights version of the checkpoint (informational)."""
    phase: int
    """Reward phase of the checkpoint (RewardPhase; informational)."""
    hidden_sizes: tuple[int, ...]
    """Actor MLP widths."""
    actor: dict[str, torch.Tensor]
    """Actor state dict (float32, CPU), in order."""
    obs_norm: NormStats
    """Observation normaliser."""
    goal_norm: NormStats
    """Goal normaliser."""
    obs_noise: float
    """The run's observation noise (config.yaml's actor.obs_noise), applied at evaluation as in the actors' tests."""

    @classmethod
    def from_checkpoint(cls, state: dict[str, Any], obs_noise: float) -> ShippedPolicy:
        """The acting part of a learner checkpoint's state (as `checkpoint.load` returns it).
        KeyError, TypeError or ValueError on a corrupt one."""
        env_id = state["env_id"]
        if env_id not in ENVS:
            raise ValueError(f"unknown env {env_id!r}")
        spec = ENVS[env_id]
        config, progress = state["config"], state["progress"]
        obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
        obs_norm.load_state_dict(state["obs_norm"])
        goal_norm.load_state_dict(state["goal_norm"])
        actor = {
            str(name): tensor.detach().to("cpu", torch.float32).clone().contiguous()
            for name, tensor in state["td3"]["actor"].items()
        }
        return cls(
            env_id=str(env_id),
            method=str(state["method"]),
            run=str(config["run"]),
            epoch=int(progress["epoch"]),
            env_steps=int(progress["env_steps"]),
            weights_version=int(progress["weights_version"]),
            phase=int(progress["phase"]),
            hidden_sizes=tuple(int(w) for w in config["hidden_sizes"]),
            actor=actor,
            obs_norm=NormStats.of(obs_norm),
            goal_norm=NormStats.of(goal_norm),
            obs_noise=float(obs_noise),
        )

    def to_dict(self) -> dict[str, Any]:
        """The file's contents: plain values and tensors only (torch.load(weights_only=True) reads them)."""
        return {
            "kind": KIND,
            "format": FORMAT,
            "env_id": self.env_id,
            "method": self.method,
            "run": self.run,
            "epoch": self.epoch,
            "env_steps": self.env_steps,
            "weights_version": self.weights_version,
            "phase": self.phase,
            "hidden_sizes": list(self.hidden_sizes),
            "actor": dict(self.actor),
            "obs_norm": self.obs_norm.to_dict(),
            "goal_norm": self.goal_norm.to_dict(),
            "obs_noise": self.obs_noise,
        }


class FoldedPolicy(nn.Module):
    """The actor behind its two normalisers, as one module: action = pi(norm(obs), norm(goal))."""

    def __init__(self, shipped: ShippedPolicy) -> None:
        super().__init__()
        spec = ENVS[shipped.env_id]
        self.actor = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, shipped.hidden_sizes)
        self.actor.load_state_dict(shipped.actor)
        for name, stats in (("obs", shipped.obs_norm), ("goal", shipped.goal_norm)):
            self.register_buffer(f"{name}_mean", stats.mean.clone().float())
            self.register_buffer(f"{name}_std", stats.std.clone().float())
        self.obs_clip, self.goal_clip = float(shipped.obs_norm.clip), float(shipped.goal_norm.clip)
        self.eval()

    def forward(self, observation: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        obs = torch.clamp((observation - self.obs_mean) / self.obs_std, -self.obs_clip, self.obs_clip)
        goal = torch.clamp((desired_goal - self.goal_mean) / self.goal_std, -self.goal_clip, self.goal_clip)
        return self.actor(obs, goal)


def path_in(run_dir: Path) -> Path:
    return Path(run_dir) / POLICY_FILE


def run_obs_noise(run_dir: Path) -> float:
    """config.yaml's actor.obs_noise (0 where unset); ShippedPolicyError naming the file."""
    path = Path(run_dir) / CONFIG_FILE
    try:
        run_config = yaml.safe_load(path.read_text())
        return float(((run_config or {}).get("actor") or {}).get("obs_noise", 0.0))
    except (OSError, yaml.YAMLError, AttributeError, TypeError, ValueError) as err:
        raise ShippedPolicyError(f"{path}: cannot read it ({one_line(err)})") from None


def write_policy(path: Path, policy: ShippedPolicy) -> None:
    """Write policy.pt atomically: beside it, fsynced, renamed over it."""
    with atomic_file.replacing(Path(path), fsync=True) as tmp:
        torch.save(policy.to_dict(), tmp)


def from_run(run_dir: Path) -> ShippedPolicy:
    """The policy in RUN_DIR/checkpoint.pt (read by `d2sr.core.checkpoint`) with config.yaml's
    obs_noise. ShippedPolicyError naming the file on a missing or corrupt checkpoint or config."""
    run_dir = Path(run_dir)
    ckpt = checkpoint.path_in(run_dir)
    try:
        state = checkpoint.load(ckpt)
    except checkpoint.CheckpointError as err:
        raise ShippedPolicyError(str(err)) from None
    if state.get("env_id") not in ENVS:
        raise ShippedPolicyError(f"{ckpt}: corrupt checkpoint, unknown env {state.get('env_id')!r}")
    obs_noise = run_obs_noise(run_dir)
    try:
        return ShippedPolicy.from_checkpoint(state, obs_noise)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ShippedPolicyError(f"{ckpt}: corrupt checkpoint ({one_line(err)})") from None


def save_policy(run_dir: Path) -> Path:
    """Write RUN_DIR/policy.pt from the run's checkpoint.pt (see `from_run`); its path."""
    path = path_in(run_dir)
    write_policy(path, from_run(run_dir))
    return path


def read_policy(file: PolicyFile) -> ShippedPolicy:
    """The policy in a located file (`run_dir.locate_policy`): a checkpoint with its run's
    config.yaml, or a policy file. ShippedPolicyError naming the file."""
    if file.kind == "checkpoint":
        assert file.run_dir is not None  # locate_policy gives a checkpoint its folder
        return from_run(file.run_dir)
    return load_policy(file.path)


def load_policy(path: Path) -> ShippedPolicy:
    """Read a policy file back (torch.load with weights_only=True: no pickled code runs).
    ShippedPolicyError naming the file on a missing, corrupt, foreign or newer one."""
    path = Path(path)
    if not path.is_file():
        raise ShippedPolicyError(f"no policy file at {path} (write one with d2sr evaluate RUN_DIR --ship)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a corrupt or foreign file can raise nearly anything
        raise ShippedPolicyError(
            f"{path}: not a d2sr policy file, torch.load(weights_only=True) cannot read it ({one_line(err, 200)})"
        ) from None
    if not isinstance(data, dict) or data.get("kind") != KIND:
        raise ShippedPolicyError(f"{path}: not a d2sr policy file (no kind {KIND!r})")
    if data.get("format") != FORMAT:
        raise ShippedPolicyError(
            f"{path}: policy file format {data.get('format')!r}, this d2sr reads format {FORMAT} only"
        )
    missing = [key for key in KEYS if key not in data]
    if missing:
        raise ShippedPolicyError(f"{path}: corrupt policy file, missing {', '.join(missing)}")
    try:
        return _checked(data)
    except (KeyError, TypeError, ValueError) as err:
        raise ShippedPolicyError(f"{path}: corrupt policy file ({one_line(err)})") from None


def _checked(data: dict[str, Any]) -> ShippedPolicy:
    """A ShippedPolicy from a file's dict; ValueError or TypeError saying what is wrong."""
    env_id = data["env_id"]
    if env_id not in ENVS:
        raise ValueError(f"unknown env {env_id!r}")
    spec = ENVS[env_id]
    hidden = data["hidden_sizes"]
    if not isinstance(hidden, list | tuple) or not hidden or not all(_is_int(w) and w > 0 for w in hidden):
        raise ValueError(f"hidden_sizes {hidden!r}: not a list of positive widths")
    actor = data["actor"]
    if not isinstance(actor, dict) or not all(isinstance(t, torch.Tensor) for t in actor.values()):
        raise TypeError("actor: not a state dict of tensors")
    shapes = expected_shapes(spec.obs_dim + spec.goal_dim, hidden, spec.act_dim)
    got = {name: tuple(t.shape) for name, t in actor.items()}
    if list(got.items()) != list(shapes.items()):
        raise ValueError(f"actor parameters {got}, expected {shapes} for {env_id} with hidden_sizes {list(hidden)}")
    for name in ("epoch", "env_steps", "weights_version", "phase"):
        if not _is_int(data[name]):
            raise TypeError(f"{name} {data[name]!r}: not an integer")
    for name in ("method", "run"):
        if not isinstance(data[name], str):
            raise TypeError(f"{name} {data[name]!r}: not a string")
    obs_noise = data["obs_noise"]
    if not isinstance(obs_noise, int | float) or isinstance(obs_noise, bool) or not obs_noise >= 0:
        raise ValueError(f"obs_noise {obs_noise!r}: not a number >= 0")
    return ShippedPolicy(
        env_id=env_id,
        method=data["method"],
        run=data["run"],
        epoch=int(data["epoch"]),
        env_steps=int(data["env_steps"]),
        weights_version=int(data["weights_version"]),
        phase=int(data["phase"]),
        hidden_sizes=tuple(int(w) for w in hidden),
        actor={str(name): t.to(torch.float32) for name, t in actor.items()},
        obs_norm=_norm(data["obs_norm"], spec.obs_dim, "obs_norm"),
        goal_norm=_norm(data["goal_norm"], spec.goal_dim, "goal_norm"),
        obs_noise=float(obs_noise),
    )


def _norm(value: Any, dim: int, name: str) -> NormStats:
    if not isinstance(value, dict) or any(key not in value for key in NORM_KEYS):
        raise ValueError(f"{name}: not a dict of {', '.join(NORM_KEYS)}")
    mean, std, count, clip = (value[key] for key in NORM_KEYS)
    for field, tensor in (("mean", mean), ("std", std)):
        if not isinstance(tensor, torch.Tensor) or tuple(tensor.shape) != (dim,):
            raise ValueError(f"{name}.{field}: not a tensor of shape ({dim},)")
    if not _is_int(count) or count < 0:
        raise ValueError(f"{name}.count {count!r}: not an integer >= 0")
    if not isinstance(clip, int | float) or isinstance(clip, bool):
        raise TypeError(f"{name}.clip {clip!r}: not a number")
    # Values (finite, std > 0, clip > 0) are checked where the actors check broadcast weights.
    return NormStats(mean.to(torch.float32), std.to(torch.float32), int(count), float(clip))


def _is_int(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)
