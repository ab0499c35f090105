"""The learner's checkpoint: one torch file in the run directory, replaced atomically.

It holds everything a resumed run needs to continue as if never stopped: networks, targets,
optimizers, normalisers, counters, phase, the switched flag and the RNG states.
"""

from __future__ import annotations

import hashlib
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from d2sr.core import atomic_file
from d2sr.core.logs import one_line
from d2sr.core.run_dir import CHECKPOINT_FILE

FORMAT = 1


class CheckpointError(RuntimeError):
    pass


def path_in(run_dir: Path) -> Path:
    return Path(run_dir) / CHECKPOINT_FILE


def save(path: Path, state: dict[str, Any]) -> None:
    """Write `state` beside `path`, fsync it, then rename it over `path`, so a crash leaves either
    the old or the new checkpoint, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file.replacing(path, fsync=True) as tmp:
        torch.save({"format": FORMAT, **state}, tmp)


def remove_leftovers(run_dir: Path) -> list[Path]:
    """Delete the temporary files of checkpoint writes that another process began and never
    renamed (it was killed mid-`save`), each up to a checkpoint's size. Only for the run's one
    learner, once it knows it is that (`Rivals`). Returns them."""
    return atomic_file.remove_leftovers(path_in(run_dir))


def load(path: Path) -> dict[str, Any]:
    """A learner checkpoint's state; CheckpointError naming the file for a missing, corrupt or
    foreign one (`d2sr train --resume`, `--branch-from` and `d2sr evaluate` all read it here)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path} (train without --resume first, or check --out-dir/--run)")
    try:
        # Our own file (numpy arrays and python objects inside), so a full unpickle is intended.
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a corrupt file can raise nearly anything from unpickling
        raise CheckpointError(f"corrupt checkpoint {path}, cannot read it: {one_line(err, 200)}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a d2sr learner checkpoint (format {FORMAT})")
    return state


def rng_state() -> dict[str, Any]:
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def write_version(run_dir: Path, version: int) -> None:
    """The highest weights version ever published, kept beside the checkpoint so a run killed
    between checkpoints still resumes with versions above everything the actors have seen."""
    atomic_file.write_text(Path(run_dir) / "weights_version", f"{version}\n")


def read_version(run_dir: Path) -> int:
    path = Path(run_dir) / "weights_version"
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return 0


def fingerprint(state: Any) -> str:
    """SHA-256 of a (nested) state of tensors and arrays: equal states, equal fingerprints."""
    digest = hashlib.sha256()

    def feed(value: Any) -> None:
        if isinstance(value, dict):
            for key in sorted(value, key=str):
                digest.update(str(key).encode())
                feed(value[key])
        elif isinstance(value, list | tuple):
            for item in value:
                feed(item)
        elif isinstance(value, torch.Tensor):
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        elif isinstance(value, np.ndarray):
            digest.update(np.ascontiguousarray(value).tobytes())
        else:
            digest.update(repr(value).encode())

    feed(state)
    return digest.hexdigest()
