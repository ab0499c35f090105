"""tools/gpu_check.py (`make gpu-check`) without a GPU: the checks that make sense on the CPU pass
and print their figures (small networks and batches: seconds), a failing or raising check is a
FAIL line with its message and exit 1, the parsers of what the GPU-only checks read (profiler
events, the benchmarks' output, nvidia-smi polls) work on inputs of those formats, and without
CUDA the script says so in one line and exits 0."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import time
import traceback
from pathlib import Path
from types import ModuleType, SimpleNamespace

import pytest
import torch

from d2sr.core.envs import env_spec

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "tools" / "gpu_check.py"


def load_tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = module  # dataclasses resolve their annotations through it
    spec.loader.exec_module(module)
    return module


gpu_check = load_tool()

CPU_CHECKS = ("placement", "agreement", "checkpoint", "weights", "timing")
SMALL = ("--env", "FetchReach-v4", "--hidden-sizes", "16", "16", "--batch-size", "32",
         "--timing-batch-sizes", "16", "64", "--timing-s", "0.05", "--torch-threads", "1")  # fmt: skip


def context(tmp_path: Path, *argv: str) -> object:
    cfg = gpu_check.parse(["--device", "cpu", *SMALL, *argv, "--work-dir", str(tmp_path)])
    return gpu_check.Context(cfg, env_spec(cfg.env), ("cpu",), tmp_path, time.monotonic() + 120)


def check_lines(out: str) -> dict[str, str]:
    return {line.split()[1]: line for line in out.splitlines() if line.startswith(("PASS ", "FAIL ", "SKIP "))}


def test_cpu_checks_pass_and_print_their_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = gpu_check.main(
        gpu_check.parse(["--device", "cpu", "--checks", *CPU_CHECKS, *SMALL, "--work-dir", str(tmp_path)])
    )
    out = capsys.readouterr().out
    lines = check_lines(out)
    assert code == 0, out
    assert set(lines) == set(CPU_CHECKS), out
    assert all(line.startswith("PASS ") and " cpu " in line for line in lines.values()), out
    assert re.search(
        r"7 batch fields, \d+ parameter/buffer/gradient tensors of 6 networks, \d+ optimizer", lines["placement"]
    )
    assert "all on cpu" in lines["placement"]
    assert re.search(r"after 20 noise-free updates at B=32: outputs max \|cpu - cpu\| 0\.00e\+00", lines["agreement"])
    assert re.search(r"cpu -> cpu: outputs 0\.0e\+00, after one more update on both 0\.0e\+00", lines["checkpoint"])
    assert re.search(r"[\d.]+ kB PolicyWeights; 6 of 6 actor tensors bit-equal", lines["weights"])
    assert "normalisers equal" in lines["weights"]
    for batch in (16, 64):
        assert re.search(rf"B={batch}: \d+\.\d+ ms/update over \d+ updates; [1-9]\d* aten op calls", lines["timing"])
    assert re.search(r"\[\d+\.\d s\]$", lines["timing"])  # every line: how long its check took
    assert out.splitlines()[-1].startswith("gpu-check: 5 passed, 0 failed, 0 skipped in ")
    assert (tmp_path / "checkpoint-cpu-to-cpu.pt").is_file()


def test_checks_that_need_cuda_are_skipped_on_the_cpu(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--device", "cpu", "--checks", "sync", "resume", "train", "export-cpu", "--work-dir", str(tmp_path)]
    assert gpu_check.main(gpu_check.parse(argv)) == 0
    lines = check_lines(capsys.readouterr().out)
    assert set(lines) == {"sync", "resume", "train", "export-cpu"}
    assert all(line.startswith("SKIP ") and line.endswith("needs a CUDA device") for line in lines.values())


def test_a_failing_or_raising_check_is_a_fail_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def raises(ctx: object, device: str) -> tuple[bool, str]:
        raise RuntimeError("called a synchronizing CUDA operation")

    checks = (
        gpu_check.Check("sync", raises, per_device=True, cuda_only=False),
        gpu_check.Check("agreement", lambda ctx, device: (False, "off by 2.0e-02"), per_device=True, cuda_only=False),
        gpu_check.Check("weights", lambda ctx, device: (True, "equal"), per_device=True, cuda_only=False),
    )
    monkeypatch.setattr(gpu_check, "CHECKS", checks)
    assert gpu_check.main(gpu_check.parse(["--device", "cpu", "--work-dir", str(tmp_path)])) == 1
    out = capsys.readouterr().out
    lines = check_lines(out)
    assert (
        lines["sync"].startswith("FAIL ")
        and "raised RuntimeError: called a synchronizing CUDA operation" in lines["sync"]
    )
    assert lines["agreement"].startswith("FAIL ") and "off by 2.0e-02" in lines["agreement"]
    assert lines["weights"].startswith("PASS ")
    assert out.splitlines()[-1].startswith("gpu-check: 1 passed, 2 failed (sync cpu, agreement cpu), 0 skipped")


def test_a_spent_budget_fails_the_checks_left_as_not_run(tmp_path: Path) -> None:
    ctx = context(tmp_path)
    ctx.deadline = time.monotonic() - 1
    result = gpu_check.run_one(ctx, gpu_check.CHECKS[0], "cpu")
    assert result.status == "FAIL" and "not run: the 600 s budget (--budget-s) was spent" in result.detail


def syncing() -> None:
    raise RuntimeError("called a synchronizing CUDA operation")  # the line the report must name


def test_call_site_names_the_line_that_synced() -> None:
    try:
        syncing()
    except RuntimeError as err:
        frames = traceback.extract_tb(err.__traceback__)
    line = syncing.__code__.co_firstlineno + 1
    site = gpu_check.call_site(frames)
    assert site.startswith(f"tests/test_gpu_check.py:{line} in syncing: raise RuntimeError(")


def test_profiler_events_count_kernels_apart_from_copies() -> None:
    cuda, cpu = torch.autograd.DeviceType.CUDA, torch.autograd.DeviceType.CPU
    events = [
        SimpleNamespace(name="ampere_sgemm_64x32_sliced1x4_tn", device_type=cuda),
        SimpleNamespace(name="void at::native::vectorized_elementwise_kernel<4>", device_type=cuda),
        SimpleNamespace(name="Memcpy HtoD (Pinned -> Device)", device_type=cuda),
        SimpleNamespace(name="Memset (Device)", device_type=cuda),
        SimpleNamespace(name="aten::addmm", device_type=cpu),
        SimpleNamespace(name="cudaLaunchKernel", device_type=cpu),
    ]
    assert gpu_check.count_ops(events, cuda=True) == (2, 2)
    assert gpu_check.count_ops(events, cuda=False) == (1, 0)


def test_the_benchmarks_figures_are_read_from_their_output() -> None:
    update = "\n".join(
        [
            "TD3 update on NVIDIA H100 80GB HBM3, FetchPush-v4, B = 256: 7 rounds of 200 updates",
            f"  {'variant':<44} {'wall ms/update':>15} {'CPU ms/update':>14}  {'wall ratio: median [min-max]':<29}",
            f"  {'today: make_batch(device=cuda) + TD3.update':<44} {3.21:>15.2f} {3.02:>14.2f}  1.000 [1.000-1.000]",
            f"  {'pinned + no float() sync per update':<44} {2.05:>15.2f} {2.01:>14.2f}  0.640 [0.610-0.700]",
            "",
            "TD3 update on NVIDIA H100 80GB HBM3, FetchPush-v4, B = 2048: 7 rounds of 100 updates",
            f"  {'today: make_batch(device=cuda) + TD3.update':<44} {5.50:>15.2f} {5.10:>14.2f}  1.000 [1.000-1.000]",
        ]
    )
    assert gpu_check.bench_update_figures(update) == (
        "B=256: today: make_batch(device=cuda) + TD3.update 3.21 ms/update, pinned + no float() sync per update "
        "2.05 ms/update; B=2048: today: make_batch(device=cuda) + TD3.update 5.50 ms/update"
    )
    learner = (
        "\ndevice cuda, torch threads 1, 3 interleaved rounds per batch size\n"
        "learner batch 256: fed by remote replay 310.2 updates/s, bare in-process loop 402.5 updates/s, ratio 0.771 "
        "(median of [0.75, 0.771, 0.8]; goal >= 0.95), wait share 0.120, time_update 2.41 ms\n"
    )
    assert gpu_check.bench_learner_figures(learner) == (
        "cuda",
        "B=256: fed 310.2 updates/s, bare 402.5, ratio 0.771, wait share 0.120",
    )
    assert gpu_check.bench_learner_figures("device cpu (no CUDA GPU here, so no --device cuda run), torch")[0] == "cpu"


def test_contexts_polled_during_a_run_pass_only_on_the_last_gpu(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    me = str(os.getpid())
    monkeypatch.setattr(gpu_check, "compute_apps", lambda: {("1", "GPU-aaa"), (me, "GPU-bbb")})
    poller = gpu_check.ContextPoller(os.getpid(), baseline={("1", "GPU-aaa")}, every_s=0.01)
    poller.start()
    deadline = time.monotonic() + 20
    while poller.polls < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    poller.stopped.set()
    poller.join(10)
    assert poller.seen == {(me, "GPU-bbb")} and poller.error is None
    assert me in poller.roles and "python" in poller.roles[me]

    ctx = context(tmp_path)

    def outcome(contexts: dict[str, list[str]]) -> object:
        rows = [
            {"updates_per_s": "350.5", "wait_share": "0.02", "test_success": "0.4", "phase": "dense", "resets": "0"},
            {"updates_per_s": "401.0", "wait_share": "0.01", "test_success": "0.9", "phase": "sparse", "resets": "1"},
        ]
        return gpu_check.TrainOutcome(tmp_path / "run", ["d2sr", "train"], 0, 42.0, tmp_path / "train.log", rows,
                                      contexts, {me: poller.roles[me]}, 40, None)  # fmt: skip

    ctx.train_run = outcome({"cuda:1": [me]})
    ok, detail = gpu_check.check_train_contexts(ctx, "cuda:1")
    assert ok, detail
    assert f"40 polls during the run, contexts new since its start: cuda:1: {me} (python" in detail
    ctx.train_run = outcome({"cuda:0": ["77"], "cuda:1": [me]})
    ok, detail = gpu_check.check_train_contexts(ctx, "cuda:1")
    assert not ok and detail.endswith("contexts on cuda:0 too")
    ctx.train_run = outcome({})
    ok, detail = gpu_check.check_train_contexts(ctx, "cuda:1")
    assert not ok and "no context on cuda:1 was listed" in detail

    ctx.train_run = outcome({"cuda:1": [me]})
    ctx.cfg.train_epochs = 2
    ok, detail = gpu_check.check_train(ctx, "cuda:1")
    assert ok, detail
    assert "updates_per_s per epoch 350.5, 401.0; wait_share 0.020, 0.010; test success 0.40, 0.90" in detail
    ctx.cfg.train_epochs = 3
    ok, detail = gpu_check.check_train(ctx, "cuda:1")
    assert not ok and "2 of 3 epochs" in detail


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is here: the script checks it")
def test_without_cuda_the_script_says_so_in_one_line_and_exits_0() -> None:
    proc = subprocess.run([sys.executable, str(SCRIPT)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [gpu_check.NO_CUDA]
    make = shutil.which("make")
    if make is None:
        return
    venv = Path(sys.executable).parent.parent
    dry = subprocess.run(
        [make, "-n", "gpu-check", f"VENV={venv}"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert dry.returncode == 0 and "tools/gpu_check.py" in dry.stdout, dry.stdout + dry.stderr
    # The real target only where its venv is set up already (it would install one otherwise).
    stamp = subprocess.run([make, "-q", f"{venv}/.d2sr-installed", f"VENV={venv}"], cwd=REPO, timeout=60)
    if stamp.returncode == 0:
        real = subprocess.run(
            [make, "gpu-check", f"VENV={venv}"], cwd=REPO, capture_output=True, text=True, timeout=300
        )
        assert real.returncode == 0, real.stdout + real.stderr
        assert gpu_check.NO_CUDA in real.stdout.splitlines()
