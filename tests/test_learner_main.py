"""`d2sr-learner`'s `main` before it trains (issue 37, items 5 and 6), without a GPU or a network:
the device of a config built in code is resolved before anything uses it, and the torch threads
a standalone learner sets by default (a GPU learner leaves the cores to the actors)."""

from __future__ import annotations

import os
import threading

import pytest
import torch

from d2sr.core import devices
from d2sr.core.config import LearnerConfig
from d2sr.learner import learner as learner_module
from d2sr.learner import main as learner_main


class Started:
    """What `main` handed the training loop, and the torch threads it set on the way."""

    def __init__(self) -> None:
        self.configs: list[LearnerConfig] = []
        self.threads: list[int] = []


@pytest.fixture
def started(monkeypatch: pytest.MonkeyPatch) -> Started:
    """`main` with the session and the training loop stood in for, on a 16-core machine without
    OMP_NUM_THREADS."""
    seen = Started()

    class Session:
        def close(self) -> None:
            pass

    def run(cfg: LearnerConfig, session: object, stop: threading.Event) -> int:
        seen.configs.append(cfg)
        return 0

    monkeypatch.setattr(learner_main, "open_session", lambda cfg: Session())
    monkeypatch.setattr(learner_module, "run", run)
    monkeypatch.setattr(torch, "set_num_threads", seen.threads.append)
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    return seen


@pytest.mark.parametrize(("gpus", "device"), [(0, "cpu"), (2, "cuda")])
def test_a_config_built_in_code_with_device_auto_reaches_the_learner_resolved(
    started: Started, monkeypatch: pytest.MonkeyPatch, gpus: int, device: str
) -> None:
    """`main` resolved `auto` and dropped the result: torch.device("auto") failed in the start-up."""
    monkeypatch.setattr(devices, "_cuda_count", lambda: gpus)
    cfg = LearnerConfig(env="FetchReach-v4", device="auto")
    assert learner_main.main(cfg, threading.Event()) == 0
    assert [c.device for c in started.configs] == [device]
    assert cfg.device == "auto"  # the caller's config is left as it was


def test_a_config_naming_a_missing_gpu_is_refused_before_anything_starts(
    started: Started, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(devices, "_cuda_count", lambda: 2)
    assert learner_main.main(LearnerConfig(env="FetchReach-v4", device="cuda:3"), threading.Event()) == 2
    assert started.configs == [] and started.threads == []


@pytest.mark.parametrize(
    ("device", "torch_threads", "omp", "want"),
    [
        ("cuda:1", None, None, [1]),  # a GPU learner: one thread, the cores to the actors (torch took 16)
        ("cuda", None, None, [1]),
        ("cpu", None, None, [4]),  # the CPU's default as before: a quarter of the cores
        ("auto", None, None, [1]),  # auto on a machine with GPUs is a GPU learner
        ("cuda:1", 3, None, [3]),  # --torch-threads first
        ("cpu", 2, "8", [2]),
        ("cuda:1", None, "6", []),  # then OMP_NUM_THREADS, which torch reads itself
        ("cpu", None, "6", []),
    ],
)
def test_the_torch_threads_a_standalone_learner_sets(
    started: Started,
    monkeypatch: pytest.MonkeyPatch,
    device: str,
    torch_threads: int | None,
    omp: str | None,
    want: list[int],
) -> None:
    monkeypatch.setattr(devices, "_cuda_count", lambda: 2)
    if omp is not None:
        monkeypatch.setenv("OMP_NUM_THREADS", omp)
    cfg = LearnerConfig(env="FetchReach-v4", device=device, torch_threads=torch_threads)
    assert learner_main.main(cfg, threading.Event()) == 0
    assert started.threads == want
