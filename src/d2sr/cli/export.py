"""`d2sr export RUN_DIR --format onnx|torchscript`: the trained actor with its normalisers
folded in, as one file that onnxruntime or `torch.jit.load` runs without d2sr.

Inputs `observation` [B, obs_dim] and `desired_goal` [B, goal_dim] (float32, raw as the env
gives them), output `action` [B, act_dim] in [-1, 1]: the deterministic action the actors take
in test episodes. The file names its env, method and training progress (ONNX metadata props,
TorchScript extra file `d2sr.json`), so `d2sr evaluate FILE` can test it. At export time it is
run on recorded observations (the run's episode log, else fresh env steps) against the PyTorch
policy, and the largest difference is printed; above 1e-4 the export fails.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import sys
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
import tyro

from d2sr.core import atomic_file
from d2sr.core.config import ConfigError, parse_command
from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.logs import one_line
from d2sr.core.version import __version__

if TYPE_CHECKING:
    from d2sr.core.shipped_policy import ShippedPolicy

log = logging.getLogger("d2sr.export")

ExportFormat = Literal["onnx", "torchscript"]
SUFFIXES: dict[str, str] = {"onnx": ".onnx", "torchscript": ".ts.pt"}
METADATA_FILE = "d2sr.json"
"""TorchScript's extra file with what the policy is (ONNX: the same keys as metadata props)."""
TOLERANCE = 1e-4
"""Largest difference from the PyTorch policy an export may have (float32 rounding is ~1e-7)."""


def metadata(shipped: ShippedPolicy) -> dict[str, str]:
    """What the exported file says it is (strings: ONNX metadata props are)."""
    return {
        "env_id": shipped.env_id,
        "method": shipped.method,
        "run": shipped.run,
        "epoch": str(shipped.epoch),
        "env_steps": str(shipped.env_steps),
        "obs_noise": str(shipped.obs_noise),
        "d2sr_version": __version__,
        "inputs": "observation, desired_goal (float32, raw)",
        "output": "action in [-1, 1]",
    }


EXPORTER_LOGGER = "torch.onnx._internal.exporter._registration"
"""Logs "torchvision is not installed. Skipping torchvision::nms" (and three more ops): torchvision's
ops are not in a d2sr policy."""
EXPORTER_WARNINGS: tuple[tuple[str, type[Warning]], ...] = (
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning),
    (r"# The axis name: batch will not be used, since it shares the same shape constraints", UserWarning),
)
"""What torch.onnx.export warns about itself on every d2sr policy: torch.export's own use of a
deprecated pytree API, and that the two inputs share the `batch` axis (as they should)."""


def _not_torchvision(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("torchvision is not installed")


@contextlib.contextmanager
def quiet_exporter() -> Iterator[None]:
    """torch.onnx.export without the notices above; every other warning and log record passes."""
    registration = logging.getLogger(EXPORTER_LOGGER)
    registration.addFilter(_not_torchvision)
    try:
        with warnings.catch_warnings():
            for message, category in EXPORTER_WARNINGS:
                warnings.filterwarnings("ignore", message=message, category=category)
            yield
    finally:
        registration.removeFilter(_not_torchvision)


def write(shipped: ShippedPolicy, fmt: str, out: Path) -> None:
    """The folded policy as `fmt` in `out` (atomically: a temporary file, then renamed)."""
    import torch

    from d2sr.core.shipped_policy import FoldedPolicy

    spec = ENVS[shipped.env_id]
    model = FoldedPolicy(shipped)
    example = (torch.zeros(1, spec.obs_dim), torch.zeros(1, spec.goal_dim))
    with atomic_file.replacing(out) as tmp:
        if fmt == "torchscript":
            with torch.no_grad():
                traced = torch.jit.trace(model, example)
            torch.jit.save(traced, str(tmp), _extra_files={METADATA_FILE: json.dumps(metadata(shipped))})
        else:
            import onnx

            batch = torch.export.Dim("batch")
            # Its progress lines (stdout) and its notices about itself are not the user's.
            with contextlib.redirect_stdout(io.StringIO()), quiet_exporter():
                torch.onnx.export(
                    model,
                    example,
                    str(tmp),
                    input_names=["observation", "desired_goal"],
                    output_names=["action"],
                    dynamic_shapes={"observation": {0: batch}, "desired_goal": {0: batch}},
                    dynamo=True,
                    external_data=False,
                )
            proto = onnx.load(str(tmp))
            for key, value in metadata(shipped).items():
                proto.metadata_props.add(key=key, value=value)
            onnx.save(proto, str(tmp))


def runner(path: Path) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], dict[str, str]]:
    """`act(observations [B, obs], goals [B, goal]) -> actions [B, act]` of an exported file, and
    its metadata; ValueError naming the file when it is not a d2sr export."""
    path = Path(path)
    try:
        if path.suffix == ".onnx":
            import onnx
            import onnxruntime

            meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
            session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])

            def act_onnx(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
                feed = {"observation": obs.astype(np.float32), "desired_goal": goal.astype(np.float32)}
                return session.run(["action"], feed)[0]

            act = act_onnx
        else:
            import torch

            files = {METADATA_FILE: ""}
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=files)
            meta = json.loads(files[METADATA_FILE] or "{}")

            def act_torchscript(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
                with torch.no_grad():
                    return module(
                        torch.from_numpy(obs.astype(np.float32)), torch.from_numpy(goal.astype(np.float32))
                    ).numpy()

            act = act_torchscript
    except ImportError as err:
        raise ValueError(f"{path}: {err}; pip install 'd2sr[export]'") from None
    except Exception as err:  # each runtime raises its own types for a file it cannot read
        raise ValueError(f"{path}: not an exported policy ({one_line(err, 200)})") from None
    if meta.get("env_id") not in ENVS:
        raise ValueError(f"{path}: not a d2sr export (no env_id among its metadata)")
    return act, meta


def recorded_inputs(run_dir: Path | None, spec: EnvSpec, limit: int = 2000) -> tuple[np.ndarray, np.ndarray, str]:
    """Observations and goals to check an export on: the run's episode log, else a few fresh
    episodes of random actions; and where they came from."""
    from d2sr.core import codec
    from d2sr.core.episode_log import read_episodes
    from d2sr.v1.episode_pb2 import Episode

    observations, goals = [], []
    for log_path in sorted(run_dir.glob("episodes*.mcap")) if run_dir is not None else []:
        for message in read_episodes(log_path):
            try:
                episode = codec.parse(Episode, message.data)
                obs = codec.decode(episode.observation, "observation", dtype=np.float32)
                goal = codec.decode(episode.desired_goal, "desired_goal", dtype=np.float32)
            except codec.CodecError:
                continue
            observations.append(obs[: len(goal)])
            goals.append(goal)
            if sum(len(g) for g in goals) >= limit:
                return np.concatenate(observations)[:limit], np.concatenate(goals)[:limit], f"{run_dir} episode log"
    if observations:
        return np.concatenate(observations), np.concatenate(goals), f"{run_dir} episode log"
    from d2sr.cli.evaluate import make_env

    env = make_env(spec, video=False)
    rng = np.random.default_rng(0)
    for episode in range(4):
        obs, _ = env.reset(seed=episode)
        for _ in range(spec.episode_steps):
            observations.append(obs["observation"])
            goals.append(obs["desired_goal"])
            obs, *_ = env.step(rng.uniform(-1, 1, spec.act_dim))
    env.close()
    return np.asarray(observations, np.float32), np.asarray(goals, np.float32), "4 fresh episodes of random actions"


@dataclass
class ExportConfig:
    """Export a run's policy (actor and normalisers, folded) to ONNX or TorchScript.

    Examples:
      d2sr export runs/reach --format onnx             # runs/reach/policy.onnx
      d2sr export runs/reach --format torchscript --out reach.ts.pt
      d2sr evaluate runs/reach/policy.onnx --episodes 100
    """

    source: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="RUN_DIR")]
    """Run directory (checkpoint.pt, else policy.pt), or a checkpoint.pt or policy.pt."""
    format: ExportFormat = "onnx"
    """onnx (onnxruntime; pip install 'd2sr[export]') or torchscript (torch.jit.load)."""
    out: Path | None = None
    """File to write (default: policy.onnx or policy.ts.pt in the run directory, else beside the policy file)."""

    def validate(self) -> None:
        if not self.source.exists():
            raise ConfigError(f"{self.source}: no such file or directory")
        if self.format == "onnx":
            for module in ("onnx", "onnxruntime", "onnxscript"):
                try:
                    __import__(module)
                except ImportError:
                    raise ConfigError(f"--format onnx needs {module}: pip install 'd2sr[export]'") from None

    def out_path(self) -> Path:
        if self.out is not None:
            return self.out
        folder = self.source if self.source.is_dir() else self.source.parent
        return folder / f"policy{SUFFIXES[self.format]}"


def export(cfg: ExportConfig) -> int:
    from d2sr.api import PolicyError, load_policy

    try:
        policy = load_policy(cfg.source)
    except PolicyError as err:
        print(f"d2sr export: error: {err}", file=sys.stderr)
        return 2
    out = cfg.out_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    write(policy.shipped, cfg.format, out)
    act, _ = runner(out)
    spec = ENVS[policy.env_id]
    observations, goals, where = recorded_inputs(policy.run_dir, spec)
    exported = act(observations, goals)
    expected, _ = policy.predict({"observation": observations, "desired_goal": goals})
    diff = float(np.max(np.abs(exported - expected)))
    if not diff <= TOLERANCE:
        out.unlink()
        print(
            f"d2sr export: error: the {cfg.format} file differs from the policy by {diff:.3g} (> {TOLERANCE:g}); not written",
            file=sys.stderr,
        )
        return 1
    print(
        f"wrote {out}: {policy.method} on {policy.env_id}, epoch {policy.epoch}; max |action difference| {diff:.2e} over {len(goals):,} observations ({where})"
    )
    return 0


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(ExportConfig, argv, prog="d2sr export")
    sys.exit(export(cfg))


__all__ = ["ExportConfig", "export", "runner", "write"]
