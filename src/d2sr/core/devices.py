"""Torch devices by name: `cpu`, `cuda` (the first GPU), `cuda:N`, and `auto` (a GPU if there is
one, else the CPU), checked before anything starts so a missing GPU is said at once, not ten
seconds later in a service's log."""

from __future__ import annotations

import re

_CUDA = re.compile(r"^cuda(:(?P<index>\d+))?$")


class DeviceError(ValueError):
    pass


def check_name(name: str) -> str:
    """`name` if it is a device name d2sr takes (its syntax only); DeviceError otherwise."""
    if name in ("cpu", "auto") or _CUDA.match(name):
        return name
    raise DeviceError(f"device must be cpu, cuda, cuda:N or auto, got {name!r}")


def is_cuda(name: str) -> bool:
    return _CUDA.match(name) is not None


def _cuda_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def resolve(name: str) -> str:
    """The device to use: `auto` resolved, and a CUDA device checked to exist on this machine
    (DeviceError naming what is missing)."""
    check_name(name)
    if name == "cpu":
        return name
    count = _cuda_count()
    if name == "auto":
        return "cuda" if count else "cpu"
    match = _CUDA.match(name)
    assert match is not None  # check_name accepted it
    index = int(match["index"] or 0)
    if count == 0:
        raise DeviceError(f"--device {name}: no CUDA device is available here (torch.cuda.is_available() is False)")
    if index >= count:
        raise DeviceError(f"--device {name}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return name


def round_robin(devices: tuple[str, ...], index: int) -> str | None:
    """The device of the `index`-th run when runs are spread over `devices` (None: no list)."""
    return devices[index % len(devices)] if devices else None


CUDA_LEARNER_THREADS = 1
"""Torch CPU threads of a learner on a GPU. Every tensor op of its update runs on the device; its
host side is one Python thread launching kernels plus the normalisers' numpy, neither of which
torch's intra-op pool runs, so more threads only spin beside the actors that need the cores."""


def learner_torch_threads(device: str, cores: int, parallel: int) -> int:
    """Torch CPU threads for each of `parallel` learners on `device` (resolved: cpu, cuda or
    cuda:N) sharing a machine of `cores` cores. On a GPU `CUDA_LEARNER_THREADS`, the cores going
    to the actors; on the CPU one core stays with the actors and replays (at 40 updates per
    episode they use a small share of it) and the rest is split among the learners."""
    check_name(device)
    if device == "auto":
        raise DeviceError("learner_torch_threads needs a resolved device (cpu, cuda or cuda:N), got 'auto'")
    if is_cuda(device):
        return CUDA_LEARNER_THREADS
    return max(1, (cores - 1) // max(parallel, 1))
