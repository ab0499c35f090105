"""What made a run (docs/design.md §8): the code, the libraries and the machine of each start,
recorded in its config.yaml and in every episode log it writes, so a result can be traced to
the commit that produced it and a comparison across commits is seen as one."""

from __future__ import annotations

import os
import platform
import socket
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from d2sr.core import devices
from d2sr.core.version import __version__

PACKAGES = ("torch", "mujoco", "gymnasium-robotics", "gymnasium", "eclipse-zenoh", "numpy")
"""Whose versions decide what a run computes."""
GIT_TIMEOUT_S = 5.0


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _git(checkout: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(checkout), *args], capture_output=True, text=True, timeout=GIT_TIMEOUT_S, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def source_checkout() -> Path | None:
    """The git checkout d2sr runs from (an editable install), or None (an installed wheel)."""
    package = Path(__file__).resolve().parents[1]  # <checkout>/src/d2sr
    top = _git(package, "rev-parse", "--show-toplevel")
    if top is None or not (Path(top) / "pyproject.toml").is_file() or package.parents[1] != Path(top).resolve():
        return None
    return Path(top)


def code() -> dict[str, Any]:
    """d2sr's version, and its git commit and whether tracked files differ from it, when run
    from a checkout (untracked files such as runs/ do not make the tree dirty)."""
    checkout = source_checkout()
    commit = _git(checkout, "rev-parse", "HEAD") if checkout else None
    status = _git(checkout, "status", "--porcelain", "--untracked-files=no") if checkout else None
    return {
        "d2sr": __version__,
        "git_commit": commit,
        "git_dirty": None if status is None else bool(status),
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _gpu(device: str | None) -> str | None:
    """The name of the CUDA device the learner trains on (`cuda`, `cuda:N`; None for a CPU one or
    none named), asked only of a torch that is already imported (the learner's, or `d2sr train`'s
    after its device check): the replay and the actors do not pay for importing it."""
    if device is None or not devices.is_cuda(device):
        return None
    torch = sys.modules.get("torch")
    try:
        if torch is not None and torch.cuda.is_available():
            return str(torch.cuda.get_device_name(int(device.partition(":")[2] or 0)))
    except (RuntimeError, AssertionError):  # an index past the machine's devices
        return None
    return None


def collect(*, device: str | None = None, **extra: Any) -> dict[str, Any]:
    """One start's record: when, the code, the library versions, the machine and, for a learner
    on `device`, its GPU; `extra` first."""
    return {
        **extra,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **code(),
        "python": platform.python_version(),
        "packages": {name: _version(name) for name in PACKAGES},
        "host": socket.gethostname(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        **({"device": device} if device is not None else {}),
        "gpu": _gpu(device),
    }


def flat(record: dict[str, Any]) -> dict[str, str]:
    """The record as MCAP metadata wants it: str to str, nested tables as dotted keys."""
    out: dict[str, str] = {}
    for key, value in record.items():
        if isinstance(value, dict):
            out.update({f"{key}.{k}": str(v) for k, v in value.items()})
        else:
            out[key] = str(value)
    return out


def commits(starts: list[dict[str, Any]]) -> list[str]:
    """The distinct commits of a run's starts, in order ('unknown' for a start without one,
    '+dirty' where tracked files differed from it)."""
    seen: list[str] = []
    for start in starts:
        commit = start.get("git_commit")
        text = (commit[:12] if commit else "unknown") + ("+dirty" if start.get("git_dirty") else "")
        if text not in seen:
            seen.append(text)
    return seen
