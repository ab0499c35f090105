"""What a resumed learner continues from besides the networks its checkpoint holds: the RNG
states (the checkpoint's `rng` entry) and the highest weights version published (a file beside
the checkpoint). The checkpoint file itself is `d2sr.core.checkpoint`'s.
"""

from __future__ import annotations

import logging
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from d2sr.core import atomic_file, devices
from d2sr.core.checkpoint import CheckpointError
from d2sr.core.python_logging import one_line

CUDA_RNG = "cuda_device"
"""Key of the learner's own CUDA generator in `rng_state`: {"index", "name", "state"}."""
LEGACY_CUDA_RNG = "cuda"
"""Key of every visible GPU's generator state, by index, in checkpoints written before `CUDA_RNG`."""

log = logging.getLogger("d2sr.learner")


def rng_state(device: torch.device | str) -> dict[str, Any]:
    """The RNG states a resumed learner on `device` continues from: torch's CPU generator, numpy's
    and Python's, and on a CUDA device that device's generator alone, recorded with its index and
    name (`CUDA_RNG`). Other GPUs' generators are not the learner's, and a CPU learner draws from
    none: they are not saved."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    device = torch.device(device)
    if device.type == "cuda":
        index = _cuda_index(device)
        state[CUDA_RNG] = {
            "index": index,
            "name": torch.cuda.get_device_name(index),
            "state": torch.cuda.get_rng_state(index),
        }
    return state


def set_rng_state(state: dict[str, Any], device: torch.device | str, *, trained_on: str | None = None) -> None:
    """Restore `rng_state`'s states for a learner on `device`.

    The CUDA generator saved is restored into this learner's device, whichever GPU wrote it: the
    learner's stream of draws continues there (trained on cuda:1, resumed on cuda:0). A checkpoint
    from before `CUDA_RNG` holds every visible GPU's state by index: the one of the device it
    trained on (`trained_on`, its config's device; unknown: this learner's index). Where no CUDA
    state fits (a CPU learner, no CUDA here, no entry for the device) none is restored, with a
    warning; a state that cannot be restored is a CheckpointError, never a raw IndexError."""
    try:
        torch.set_rng_state(state["torch"])
        np.random.set_state(state["numpy"])
        random.setstate(state["python"])
    except Exception as err:  # wrong types or sizes in a foreign or damaged file: anything can come
        raise CheckpointError(f"the checkpoint's RNG states cannot be restored: {one_line(err, 200)}") from None
    device = torch.device(device)
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    index = device.index if device.index is not None else (torch.cuda.current_device() if count else 0)
    saved = _saved_cuda_state(state, trained_on, index)
    if isinstance(saved, str):  # no state of the learner's own CUDA generator
        if device.type == "cuda":
            level = logging.WARNING if LEGACY_CUDA_RNG in state else logging.INFO
            log.log(level, "%s: %s's CUDA generator is not restored, it continues from the seed", saved, device)
        return
    was, generator = saved
    if device.type != "cuda":
        log.warning("the checkpoint's CUDA RNG state (%s) is not restored: this learner runs on the CPU", was)
        return
    if index >= count:
        why = f"{device} is not among this machine's {count} GPUs" if count else "no CUDA device is available here"
        log.warning("the checkpoint's CUDA RNG state (%s) is not restored: %s", was, why)
        return
    try:
        torch.cuda.set_rng_state(generator, index)
    except Exception as err:  # a damaged state: torch raises RuntimeError, TypeError or IndexError
        raise CheckpointError(
            f"the checkpoint's CUDA RNG state ({was}) cannot be restored: {one_line(err, 200)}"
        ) from None
    here = f"cuda:{index} ({torch.cuda.get_device_name(index)})"
    if was != here:
        log.info("the CUDA RNG state of %s continues on %s", was, here)


def _saved_cuda_state(state: dict[str, Any], trained_on: str | None, index: int) -> tuple[str, torch.Tensor] | str:
    """(which GPU's it is, e.g. "cuda:1 (NVIDIA H100)", its state): the CUDA generator of the
    learner that wrote the checkpoint; or why there is none, for the log. `index`: the entry of a
    checkpoint from before `CUDA_RNG` to take when `trained_on` does not say."""
    own = state.get(CUDA_RNG)
    if own is not None:
        return f"cuda:{own['index']} ({own['name']})", own["state"]
    if trained_on is not None and not devices.is_cuda(trained_on) and trained_on != "auto":
        return f"the checkpoint's learner ran on {trained_on}, drawing from no CUDA generator"
    legacy = state.get(LEGACY_CUDA_RNG)
    if not legacy:
        return "the checkpoint holds no CUDA RNG state (its learner ran on the CPU)"
    if trained_on is not None and devices.is_cuda(trained_on):
        index = int(trained_on.partition(":")[2] or 0)
    if index >= len(legacy):
        return f"the checkpoint holds the CUDA RNG states of {len(legacy)} GPUs by index, none for cuda:{index}"
    return f"cuda:{index}", legacy[index]


def _cuda_index(device: torch.device) -> int:
    return device.index if device.index is not None else torch.cuda.current_device()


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
