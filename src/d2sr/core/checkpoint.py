"""The checkpoint file format: checkpoint.pt, one torch file in the run directory, replaced
atomically, its dict tagged with `FORMAT`.

The learner writes it (`Learner.save_checkpoint`), with everything a resumed run needs to continue
as if never stopped: networks, targets, optimizers, normalisers, counters, phase, the switched flag
and the RNG states (`d2sr.learner.resume_state`). `d2sr train --resume`, `--branch-from`,
`d2sr evaluate` and `d2sr.core.shipped_policy` read it here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from d2sr.core import atomic_file
from d2sr.core.python_logging import one_line
from d2sr.core.run_dir import CHECKPOINT_FILE

FORMAT = 1
"""The file's `format`: `load` refuses a dict without it."""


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
    learner, once it knows it is that (`DuplicateServiceWatch`). Returns them."""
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
