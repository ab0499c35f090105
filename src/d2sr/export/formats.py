"""An exported policy file, ONNX or TorchScript: the names it ends in, what it says it is
(its metadata), writing one from a policy, and running one (`runner`, which `d2sr evaluate
FILE` uses)."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from d2sr.core import atomic_file
from d2sr.core.envs import ENVS
from d2sr.core.python_logging import one_line
from d2sr.core.version import __version__

if TYPE_CHECKING:
    from d2sr.core.shipped_policy import ShippedPolicy


ExportFormat = Literal["onnx", "torchscript"]


SUFFIXES: dict[str, str] = {"onnx": ".onnx", "torchscript": ".ts.pt"}


EXPORTED = tuple(SUFFIXES.values())
"""The files d2sr export writes, by name ending."""


def is_exported(path: Path) -> bool:
    return Path(path).is_file() and Path(path).name.endswith(EXPORTED)


METADATA_FILE = "d2sr.json"
"""TorchScript's extra file with what the policy is (ONNX: the same keys as metadata props)."""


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
