"""The learner's checkpoints (src/d2sr/core/checkpoint.py, services/learner/resume_state.py): the TD3 state and the RNG states
written atomically and read back, a write cut short cleaned up, a missing or foreign file a clear
error; and the RNG states across devices (issue 37, item 1), without a GPU: torch.cuda is faked
as N GPUs whose generators hold distinct states and whose restore raises IndexError past the
device count, as torch's does. Only the learner's own CUDA generator is saved and restored; a
checkpoint from before that (every GPU's state by index) still resumes; where no state fits none
is restored, with a warning; a bad state is a CheckpointError."""

from __future__ import annotations

import logging
import random
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from support.learner import make_td3, params_of, same, tiny_batch

from d2sr.core import atomic_file, checkpoint
from d2sr.core.config import LearnerConfig, to_dict
from d2sr.core.envs import env_spec
from d2sr.core.methods import method
from d2sr.core.normalizer import Normalizer
from d2sr.learner import resume_state, startup
from d2sr.learner.td3 import TD3, TD3Params
from d2sr.v1.replay_pb2 import ReplayStats


class FakeGpus:
    """`count` GPUs as torch.cuda shows them: names, per-device generator states, restores seen."""

    def __init__(self, count: int) -> None:
        self.count = count
        self.states = {i: torch.full((16,), i + 1, dtype=torch.uint8) for i in range(count)}
        self.read: list[int] = []
        self.restored: list[tuple[int, torch.Tensor]] = []

    def index(self, device: int | str | torch.device = "cuda") -> int:
        if isinstance(device, int):
            return device
        index = torch.device(device).index
        return 0 if index is None else index

    def get_rng_state(self, device: int | str | torch.device = "cuda") -> torch.Tensor:
        index = self.index(device)
        if index >= self.count:
            raise IndexError("tuple index out of range")
        self.read.append(index)
        return self.states[index].clone()

    def set_rng_state(self, new_state: torch.Tensor, device: int | str | torch.device = "cuda") -> None:
        index = self.index(device)
        if index >= self.count:  # torch: default_generators[index]
            raise IndexError("tuple index out of range")
        if not isinstance(new_state, torch.Tensor) or new_state.dtype != torch.uint8:
            raise TypeError("RNG state must be a torch.ByteTensor")
        self.restored.append((index, new_state.clone()))

    def name(self, device: int | str | torch.device | None = None) -> str:
        return f"Fake GPU {self.index(0 if device is None else device)}"


Gpus = Callable[[int], FakeGpus]


@pytest.fixture
def gpus(monkeypatch: pytest.MonkeyPatch) -> Gpus:
    """Call with a count: torch.cuda (and torch.cuda.random, which torch's *_all functions use)
    then shows that many fake GPUs."""

    def install(count: int) -> FakeGpus:
        fake = FakeGpus(count)
        for module in (torch.cuda, torch.cuda.random):
            monkeypatch.setattr(module, "device_count", lambda: fake.count)
            monkeypatch.setattr(module, "get_rng_state", fake.get_rng_state)
            monkeypatch.setattr(module, "set_rng_state", fake.set_rng_state)
            monkeypatch.setattr(module, "current_device", lambda: 0)
        monkeypatch.setattr(torch.cuda, "is_available", lambda: fake.count > 0)
        monkeypatch.setattr(torch.cuda, "get_device_name", fake.name)
        return fake

    return install


def host_states() -> dict[str, object]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def test_a_cpu_learner_saves_no_cuda_generator_even_where_gpus_are_visible(gpus: Gpus) -> None:
    fake = gpus(2)
    state = resume_state.rng_state("cpu")
    assert set(state) == {"torch", "numpy", "python"} and fake.read == []


def test_a_cuda_learner_saves_its_own_devices_generator_with_its_index_and_name(gpus: Gpus) -> None:
    fake = gpus(2)
    state = resume_state.rng_state("cuda:1")
    own = state[resume_state.CUDA_RNG]
    assert (own["index"], own["name"]) == (1, "Fake GPU 1") and torch.equal(own["state"], fake.states[1])
    assert fake.read == [1] and resume_state.LEGACY_CUDA_RNG not in state
    assert resume_state.rng_state("cuda")[resume_state.CUDA_RNG]["index"] == 0  # `cuda`: the current device


def test_trained_on_cuda1_resumed_on_cuda0_with_one_gpu_continues_the_learners_generator(
    gpus: Gpus,
    caplog: pytest.LogCaptureFixture,
) -> None:
    gpus(2)
    state = resume_state.rng_state("cuda:1")
    one = gpus(1)  # the machine that resumes sees one GPU
    caplog.set_level(logging.INFO, "d2sr.learner")
    resume_state.set_rng_state(state, "cuda:0")
    assert len(one.restored) == 1
    index, restored = one.restored[0]
    assert index == 0 and torch.equal(restored, torch.full((16,), 2, dtype=torch.uint8))  # cuda:1's
    assert "the CUDA RNG state of cuda:1 (Fake GPU 1) continues on cuda:0 (Fake GPU 0)" in caplog.text


def test_a_checkpoint_with_every_gpus_state_resumes_with_the_one_it_trained_on(
    gpus: Gpus,
    caplog: pytest.LogCaptureFixture,
) -> None:
    legacy = {
        **host_states(),
        "cuda": [torch.full((16,), 1, dtype=torch.uint8), torch.full((16,), 2, dtype=torch.uint8)],
    }
    fake = gpus(1)
    resume_state.set_rng_state(legacy, "cuda:0", trained_on="cuda:1")  # fewer GPUs than it was written with
    assert [(i, int(s[0])) for i, s in fake.restored] == [(0, 2)]
    resume_state.set_rng_state(legacy, "cuda", trained_on=None)  # no config to say: this learner's index
    assert [(i, int(s[0])) for i, s in fake.restored[1:]] == [(0, 1)]
    fake.restored.clear()
    resume_state.set_rng_state(legacy, "cuda:0", trained_on="cuda")  # `cuda` trained on cuda:0
    assert [(i, int(s[0])) for i, s in fake.restored] == [(0, 1)]
    fake.restored.clear()
    resume_state.set_rng_state({**legacy, "cuda": legacy["cuda"][:1]}, "cuda:0", trained_on="cuda:1")
    assert fake.restored == []
    assert "the CUDA RNG states of 1 GPUs by index, none for cuda:1" in caplog.text
    assert "cuda:0's CUDA generator is not restored" in caplog.text
    resume_state.set_rng_state(legacy, "cuda:0", trained_on="cpu")  # a CPU learner's: none was drawn from
    resume_state.set_rng_state(host_states(), "cuda:0")  # a checkpoint without any CUDA state
    assert fake.restored == []


def test_a_cuda_state_with_no_cuda_device_to_take_it_is_skipped_with_a_warning(
    gpus: Gpus,
    caplog: pytest.LogCaptureFixture,
) -> None:
    gpus(2)
    state = resume_state.rng_state("cuda:1")
    torch.manual_seed(5)
    want = torch.rand(3)
    torch.manual_seed(5)
    state.update(torch=torch.get_rng_state())
    fake = gpus(0)
    resume_state.set_rng_state(state, "cpu")  # resumed on a machine without CUDA, on the CPU
    assert torch.equal(torch.rand(3), want) and fake.restored == []  # the CPU generator came back
    assert "CUDA RNG state (cuda:1 (Fake GPU 1)) is not restored: this learner runs on the CPU" in caplog.text
    caplog.clear()
    resume_state.set_rng_state(state, "cuda:0")
    assert "not restored: no CUDA device is available here" in caplog.text
    fake = gpus(2)
    caplog.clear()
    resume_state.set_rng_state(state, "cuda:2")  # a device past the count: skipped, not an IndexError
    assert fake.restored == [] and "cuda:2 is not among this machine's 2 GPUs" in caplog.text


def test_a_state_that_cannot_be_restored_is_a_checkpoint_error(gpus: Gpus) -> None:
    gpus(1)
    with pytest.raises(checkpoint.CheckpointError, match="RNG states cannot be restored"):
        resume_state.set_rng_state({**host_states(), "torch": "not a state"}, "cpu")
    with pytest.raises(checkpoint.CheckpointError, match="RNG states cannot be restored"):
        resume_state.set_rng_state({"torch": torch.get_rng_state()}, "cpu")  # numpy's and Python's missing
    damaged = {**host_states(), resume_state.CUDA_RNG: {"index": 0, "name": "Fake GPU 0", "state": "junk"}}
    with pytest.raises(checkpoint.CheckpointError, match=r"CUDA RNG state \(cuda:0 \(Fake GPU 0\)\) cannot be"):
        resume_state.set_rng_state(damaged, "cuda:0")


def resumable(tmp_path: Path, rng: dict[str, object], trained_on: str) -> tuple[LearnerConfig, dict[str, object]]:
    cfg = LearnerConfig(env="FetchReach-v4", hidden_sizes=(16, 16), out_dir=tmp_path)
    spec = env_spec(cfg.env)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, cfg.hidden_sizes, TD3Params.of(cfg))
    state = {
        "config": {**to_dict(cfg), "device": trained_on},
        "td3": td3.state_dict(),
        "obs_norm": Normalizer(spec.obs_dim).state_dict(),
        "goal_norm": Normalizer(spec.goal_dim).state_dict(),
        "progress": {"phase": method("d2sr").initial_phase, "epoch": 4, "updates": 100},
        "rng": rng,
    }
    path = checkpoint.path_in(tmp_path)
    checkpoint.save(path, state)
    return cfg, checkpoint.load(path)


def test_the_start_up_resumes_a_checkpoint_written_with_more_gpus_on_the_cpu(
    gpus: Gpus,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The learner's own start-up (`startup.build`) on a machine with one GPU visible, from a
    checkpoint of a learner on cuda:1 of two, written before only the learner's generator was
    saved: it resumes (it raised IndexError), saying the CUDA state is not restored."""
    legacy = {
        **host_states(),
        "cuda": [torch.full((16,), 1, dtype=torch.uint8), torch.full((16,), 2, dtype=torch.uint8)],
    }
    cfg, state = resumable(tmp_path, legacy, trained_on="cuda:1")
    fake = gpus(1)
    progress, *_ = startup.build(cfg, env_spec(cfg.env), method(cfg.rewards.method), ReplayStats(), state)
    assert progress.epoch == 4 and fake.restored == []
    assert "CUDA RNG state (cuda:1) is not restored: this learner runs on the CPU" in caplog.text


# --- the TD3 state, atomic writes, leftovers, errors --------------------------------------------


def test_td3_state_dict_roundtrip_and_atomic_checkpoint(tmp_path: Path) -> None:
    td3 = make_td3()
    for _ in range(3):
        td3.update(tiny_batch(8))
    path = checkpoint.path_in(tmp_path)
    checkpoint.save(path, {"td3": td3.state_dict(), "rng": resume_state.rng_state("cpu")})
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary file left
    other = make_td3()
    other.reset()
    state = checkpoint.load(path)
    other.load_state_dict(state["td3"])
    assert same(params_of(td3.actor), params_of(other.actor))
    assert same(params_of(td3.target_critic2), params_of(other.target_critic2))
    assert (
        other.updates == 3
        and other.critic_opt.state_dict()["state"].keys() == td3.critic_opt.state_dict()["state"].keys()
    )
    # The RNG states come back: the same draws follow.
    resume_state.set_rng_state(state["rng"], "cpu")
    first = torch.rand(3)
    resume_state.set_rng_state(state["rng"], "cpu")
    assert torch.equal(first, torch.rand(3))


def test_a_checkpoint_write_cut_short_leaves_a_file_the_next_learner_removes(tmp_path: Path) -> None:
    path = checkpoint.path_in(tmp_path)
    checkpoint.save(path, {"rng": resume_state.rng_state("cpu")})
    killed = atomic_file.temporary_path(path, 4194305)  # a learner killed between open and rename
    killed.write_bytes(b"half a checkpoint")
    mine = atomic_file.temporary_path(path)  # this process's own write in progress
    mine.write_bytes(b"")
    others = [tmp_path / "episodes.mcap", atomic_file.temporary_path(tmp_path / "branch.json", 4194305)]
    for other in others:
        other.write_bytes(b"x")
    assert checkpoint.remove_leftovers(tmp_path) == [killed]
    assert not killed.exists() and mine.exists() and all(p.exists() for p in others)
    assert checkpoint.load(path)["rng"]  # the checkpoint itself untouched
    assert checkpoint.remove_leftovers(tmp_path) == []


def test_missing_or_foreign_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.load(checkpoint.path_in(tmp_path))
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="cannot read"):
        checkpoint.load(checkpoint.path_in(tmp_path))
