"""Devices by name (cpu, cuda, cuda:N, auto), checked before anything starts, and an experiment's
runs spread over several GPUs: the assignment is tested without a GPU."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from support.processes import run_d2sr

from d2sr.core import devices
from d2sr.core.config import parse_args
from d2sr.experiments import ExperimentConfig, plan, resolved_settings


@pytest.fixture
def two_gpus(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(devices, "_cuda_count", lambda: 2)


@pytest.mark.parametrize("name", ["cpu", "cuda", "cuda:0", "cuda:12", "auto"])
def test_device_names_d2sr_takes(name: str) -> None:
    assert devices.check_name(name) == name


@pytest.mark.parametrize("name", ["gpu", "cuda:", "cuda:-1", "cuda:x", "CPU", "mps", ""])
def test_other_names_are_refused_by_name(name: str) -> None:
    with pytest.raises(devices.DeviceError, match="cpu, cuda, cuda:N or auto"):
        devices.check_name(name)


def test_resolving_on_this_machine() -> None:
    assert devices.resolve("cpu") == "cpu"
    if torch.cuda.is_available():
        assert devices.resolve("auto") == "cuda"
        return
    assert devices.resolve("auto") == "cpu"
    with pytest.raises(devices.DeviceError, match=r"--device cuda:1: no CUDA device is available here"):
        devices.resolve("cuda:1")


def test_resolving_with_two_gpus(two_gpus: None) -> None:
    assert devices.resolve("auto") == "cuda" and devices.resolve("cuda:1") == "cuda:1"
    with pytest.raises(devices.DeviceError, match=r"has 2 CUDA device\(s\), cuda:0 to cuda:1"):
        devices.resolve("cuda:2")
    from d2sr.core.config import auto_profile

    assert auto_profile("cuda:1") == auto_profile("auto") == "paper" and auto_profile("cpu") == "cpu"


def test_an_experiment_spreads_its_runs_round_robin_in_launch_order(two_gpus: None) -> None:
    args = ["baselines", "--seeds", "2", "--profile", "cpu", "--devices", "cuda:0", "cuda:1"]
    cfg = parse_args(ExperimentConfig, args, prog="t")
    runs = plan(cfg)
    assert [r.device for r in runs] == ["cuda:0", "cuda:1"] * (len(runs) // 2)
    assert all(r.line(Path("root")).endswith(f" device={r.device}") for r in runs)
    without = plan(parse_args(ExperimentConfig, args[:6], prog="t"))
    assert all(r.device is None and "device=" not in r.line(Path("root")) for r in without)


def test_the_planned_settings_carry_each_runs_device(two_gpus: None) -> None:
    from d2sr.experiments.reuse import planned_settings

    cfg = parse_args(ExperimentConfig, ["ablation", "--seeds", "1", "--devices", "cuda:1"], prog="t")
    assert {planned_settings(cfg, r)["train"]["device"] for r in plan(cfg)} == {"cuda:1"}
    # A CPU learner's share of the machine (3 threads here) is no GPU learner's: it takes one.
    assert {planned_settings(cfg, r, threads=3)["train"]["torch_threads"] for r in plan(cfg)} == {1}
    on_cpu = parse_args(ExperimentConfig, ["ablation", "--seeds", "1", "--profile", "cpu"], prog="t")
    assert {planned_settings(on_cpu, r, threads=3)["train"]["torch_threads"] for r in plan(on_cpu)} == {3}


def test_train_without_cuda_says_so_before_anything_starts(tmp_path: Path) -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    out = run_d2sr("train", "--device", "cuda", "--env", "FetchReach-v4", "--runs-dir", str(tmp_path), "--run", "r")
    assert out.returncode == 2 and "--device cuda: no CUDA device is available here" in out.stderr, out.stderr
    assert not (tmp_path / "r").exists()  # no run directory, no services


def test_experiment_devices_are_checked_and_refused_with_slurm(tmp_path: Path) -> None:
    if not torch.cuda.is_available():  # a local launch checks them up front, before any run starts
        out = run_d2sr("experiment", "baselines", "--devices", "cuda:0", "--seeds", "1", "--runs-dir", str(tmp_path))
        assert out.returncode == 2 and "--devices: --device cuda:0: no CUDA device" in out.stderr, out.stderr
        assert not (tmp_path / "baselines").exists()
    out = run_d2sr("experiment", "baselines", "--launcher", "slurm", "--devices", "cuda:0", "--dry-run")
    assert out.returncode == 2 and "a Slurm job has its own (--slurm-gpus)" in out.stderr, out.stderr


def test_a_gpu_experiment_is_planned_on_a_machine_without_one(tmp_path: Path) -> None:
    """A login node plans Slurm GPU jobs (each job's `d2sr train` checks its node's GPU) and
    --dry-run or --status plans local GPU runs; device names are still checked, in either form."""
    slurm = ["noise", "--launcher", "slurm", "--slurm-partition", "gpu", "--slurm-gpus", "1", "--device", "cuda"]
    cfg = parse_args(ExperimentConfig, [*slurm, "--seeds", "1", "--runs-dir", str(tmp_path)], prog="t")
    assert cfg.device == "cuda" and cfg.profile == "paper"
    resolved_settings(cfg, plan(cfg)[-1])  # each run's services, as the job's `d2sr train` resolves them
    spread = ["baselines", "--seeds", "1", "--devices", "cuda:0,cuda:1", "--dry-run"]
    assert [r.device for r in plan(parse_args(ExperimentConfig, spread, prog="t"))] == [
        "cuda:0",
        "cuda:1",
        "cuda:0",
        "cuda:1",
        "cuda:0",
    ]
    spaced = parse_args(ExperimentConfig, ["baselines", "--status", "--devices", "cuda:0", "cuda:1"], prog="t")
    assert spaced.devices == ("cuda:0", "cuda:1")
    out = run_d2sr("experiment", *slurm[:-1], "gpu0", "--dry-run")
    assert out.returncode == 2 and "device must be cpu, cuda, cuda:N or auto, got 'gpu0'" in out.stderr, out.stderr
    out = run_d2sr("experiment", "baselines", "--devices", "cuda:0,gpu1", "--dry-run")
    assert out.returncode == 2 and "got 'gpu1'" in out.stderr, out.stderr


def test_runs_spread_over_gpus_get_the_gpu_profile_without_device_cuda(two_gpus: None, tmp_path: Path) -> None:
    """`--devices cuda:0 cuda:1` alone once trained every run at the cpu profile's batch 256:
    `--profile auto` is chosen for the devices the runs get."""
    from d2sr.experiments import resolved_settings, train_argv

    args = ["baselines", "--seeds", "1", "--devices", "cuda:0", "cuda:1", "--runs-dir", str(tmp_path)]
    cfg = parse_args(ExperimentConfig, args, prog="t")
    assert cfg.profile == "paper"
    run = plan(cfg)[1]
    assert run.device == "cuda:1" and resolved_settings(cfg, run)["learner"]["batch_size"] == 2048
    argv = train_argv(cfg, run, threads=1)
    assert argv[argv.index("--profile") + 1] == "paper"
    chosen = parse_args(ExperimentConfig, ["baselines", "--devices", "cuda:0", "--profile", "cpu"], prog="t")
    assert chosen.profile == "cpu"  # a profile given is kept
    with pytest.raises(SystemExit) as refused:
        parse_args(ExperimentConfig, ["baselines", "--devices", "cpu", "cuda:0"], prog="t")
    assert refused.value.code == 2


@pytest.mark.parametrize(
    ("cores", "parallel", "want"),
    [(1, 1, 1), (2, 1, 1), (3, 1, 2), (16, 1, 15), (16, 4, 3), (16, 0, 15), (8, 3, 2), (4, 8, 1), (64, 2, 31)],
)
def test_a_cpu_learner_takes_the_cores_less_one_split_among_the_runs(cores: int, parallel: int, want: int) -> None:
    """The rule `d2sr train` and `d2sr experiment` have given CPU learners (`learner_threads`)."""
    assert devices.learner_torch_threads("cpu", cores, parallel) == want


@pytest.mark.parametrize("device", ["cuda", "cuda:0", "cuda:3"])
@pytest.mark.parametrize(("cores", "parallel"), [(2, 1), (16, 1), (64, 4)])
def test_a_gpu_learner_takes_one_thread_and_leaves_the_cores_to_the_actors(
    device: str, cores: int, parallel: int
) -> None:
    assert devices.learner_torch_threads(device, cores, parallel) == devices.CUDA_LEARNER_THREADS == 1


@pytest.mark.parametrize("device", ["auto", "gpu"])
def test_learner_threads_need_a_resolved_device(device: str) -> None:
    with pytest.raises(devices.DeviceError):
        devices.learner_torch_threads(device, 16, 1)
