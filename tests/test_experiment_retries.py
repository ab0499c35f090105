"""`d2sr experiment` retries a run whose `d2sr train` failed by resuming it (--retries, default
2), never one that was refused (exit 2) or stopped (exit 0), and `--status` says how often."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from support.processes import descendants, tiny_experiment_args, wait_until

from d2sr.experiments.plans import PlannedRun
from d2sr.experiments.runs import count_retry, retries_done, retryable

BIN = Path(sys.executable).parent


def test_what_a_retry_may_heal() -> None:
    assert retryable(1) and retryable(-signal.SIGKILL)
    assert not retryable(0), "exit 0 unfinished: it was stopped, an operator's choice"
    assert not retryable(2), "a refusal would be refused again"


def test_retries_are_counted_beside_the_plan(tmp_path: Path) -> None:
    run = PlannedRun(name="sparse-s0", method="sparse", dense_reward="r3", noise=0.0, seed=0, epochs=2)
    assert retries_done(tmp_path, run) == 0
    assert count_retry(tmp_path, run) == 1 and count_retry(tmp_path, run) == 2
    assert retries_done(tmp_path, run) == 2


def test_negative_retries_fail_before_anything_starts(tmp_path: Path) -> None:
    out = subprocess.run(
        [str(BIN / "d2sr"), "experiment", "baselines", "--retries", "-1", *tiny_experiment_args(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2 and "retries must be >= 0" in out.stderr
    assert not (tmp_path / "baselines").exists()


def train_pid(experiment_pid: int) -> int | None:
    """The `d2sr train` process the experiment started."""
    for pid in descendants(experiment_pid):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"d2sr.cli.main" in argv and b"train" in argv:
            return pid
    return None


@pytest.mark.slow
def test_a_run_whose_train_was_killed_is_resumed_and_finishes(tmp_path: Path) -> None:
    args = ["baselines", "--seeds", "1", "--variants", "sparse", *tiny_experiment_args(tmp_path)]
    args[args.index("--epochs") + 1] = "6"
    experiment = subprocess.Popen([str(BIN / "d2sr"), "experiment", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    run_dir = tmp_path / "baselines" / "sparse-s0"

    def epochs() -> int:
        try:
            with open(run_dir / "metrics.csv", newline="") as f:
                return len(list(csv.DictReader(f)))
        except OSError:
            return 0

    try:
        wait_until(lambda: epochs() >= 2, 300, "two epochs")
        pid = wait_until(lambda: train_pid(experiment.pid), 30, "the run's d2sr train")
        assert isinstance(pid, int)
        os.kill(pid, signal.SIGKILL)
        out, _ = experiment.communicate(timeout=600)
    finally:
        if experiment.poll() is None:
            experiment.kill()
            experiment.wait()
    assert experiment.returncode == 0, out
    assert "sparse-s0: failed (exit -9); retry 1, resuming it" in out
    with open(run_dir / "metrics.csv", newline="") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == [1, 2, 3, 4, 5, 6], "each epoch once"

    status = subprocess.run([str(BIN / "d2sr"), "experiment", *args, "--status"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert status.returncode == 0, status.stderr
    line = next(line for line in status.stdout.splitlines() if line.startswith("sparse-s0"))
    assert " done " in line and "retried 1x" in line, status.stdout
