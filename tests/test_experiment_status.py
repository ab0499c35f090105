"""`d2sr experiment NAME --status`: one line per planned run (state, epoch, test success,
evaluation, env steps, commits, ETA) read from the run directories alone, while the experiment
runs, after it is stopped, and for every state on hand-made run directories."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from support.processes import TINY, frozen, wait_until
from support.processes import run_d2sr as d2sr
from support.processes import tiny_experiment_args as tiny_args

from d2sr.core import provenance
from d2sr.core import run_dir as run_files
from d2sr.core.config import parse_args
from d2sr.experiments import ExperimentConfig, plan, print_status

COLUMNS = ("run", "state", "epoch", "test", "eval", "steps", "commit", "eta")


def table(stdout: str) -> tuple[dict[str, dict[str, str]], str]:
    """The status table by run name (the columns, then `note`: the rest of the line), and the summary line."""
    lines = [line for line in stdout.strip().splitlines() if not line.startswith("note: ")]
    assert lines[1].split() == [*COLUMNS, "note"], lines
    rows = {}
    for line in lines[2:-1]:
        cells = line.split(maxsplit=len(COLUMNS))
        row = dict(zip(COLUMNS, cells, strict=False))
        row["note"] = cells[len(COLUMNS)] if len(cells) > len(COLUMNS) else ""
        rows[row["run"]] = row
    return rows, lines[-1]


def write_run(
    run_dir: Path,
    walls: list[float],
    *,
    first_epoch: int = 1,
    branch_from: str | None = None,
    commits: tuple[tuple[str, bool], ...] = (("a" * 40, False),),
) -> None:
    """A run directory as `d2sr train` leaves it: config.yaml with a start record per commit,
    metrics.csv with one row per wall time (cumulative seconds)."""
    run_dir.mkdir(parents=True)
    records = [{"start": i, "git_commit": c, "git_dirty": dirty} for i, (c, dirty) in enumerate(commits)]
    train = {"method": "dense", "branch_from": str(run_dir.parent / branch_from) if branch_from else None}
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"train": train, "provenance": records}))
    if walls:
        with open(run_dir / "metrics.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["epoch", "env_steps", "test_success", "switched", "wall_time_s"])
            for i, wall in enumerate(walls):
                epoch = first_epoch + i
                writer.writerow([epoch, 100 * epoch, f"{epoch / 10:.2f}", 0, wall])


@pytest.fixture
def lock_holder() -> Iterator[list[subprocess.Popen]]:
    """Processes that hold a run directory's .lock as `d2sr train` does (killed after the test)."""
    procs: list[subprocess.Popen] = []
    yield procs
    for proc in procs:
        proc.kill()
        proc.wait()


def hold_lock(run_dir: Path, procs: list[subprocess.Popen]) -> None:
    code = "import fcntl, sys, time; f = open(sys.argv[1], 'a'); fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(600)"
    proc = subprocess.Popen([sys.executable, "-c", code, str(run_dir / ".lock")], stdout=subprocess.PIPE, text=True)
    procs.append(proc)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"


def every_file(root: Path) -> dict[str, float]:
    return {str(p.relative_to(root)): p.stat().st_mtime for p in root.rglob("*")}


@pytest.mark.parametrize(("parallel", "eta"), [(1, "0:02:55"), (2, "0:01:30")])
def test_status_reads_every_state_from_hand_made_run_directories(
    tmp_path: Path, lock_holder: list[subprocess.Popen], capsys: pytest.CaptureFixture[str], parallel: int, eta: str
) -> None:
    argv = ["baselines", "--seeds", "2", "--epochs", "4", "--switch-epoch", "2"]
    cfg = parse_args(ExperimentConfig, [*argv, "--runs-dir", str(tmp_path), "--parallel", str(parallel)], prog="t")
    root = tmp_path / "baselines"
    plan_dir = root / ".plan"
    plan_dir.mkdir(parents=True)
    # done: the prefix of seed 0, and its Dense branch (evaluated, started at two commits).
    write_run(root / "prefix-s0", [10, 20])
    write_run(
        root / "dense-s0",
        [30, 40],
        first_epoch=3,
        branch_from="prefix-s0",
        commits=(("a" * 40, False), ("b" * 40, True)),
    )
    (root / "dense-s0" / "evaluation.json").write_text(json.dumps({"success_rate": 0.75, "episodes": 20}))
    # running: a live process holds its .lock; its last epoch ended 5 s ago.
    write_run(root / "sparse-s0", [10, 20])
    hold_lock(root / "sparse-s0", lock_holder)
    # failed: the learner died with a traceback; `d2sr train` said so.
    write_run(root / "d2s-s0", [30], first_epoch=3, branch_from="prefix-s0")
    (root / "d2s-s0" / "logs").mkdir()
    (root / "d2s-s0" / "logs" / "learner.log").write_text(
        "10:00:01 INFO learner d2sr.learner: learner ready\nTraceback (most recent call last):\n"
        '  File "learner.py", line 1, in <module>\n    run()\nRuntimeError: CUDA out of memory\n'
    )
    (plan_dir / "d2s-s0.out").write_text(
        "\rd2s-s0:  50%|█████     | 2/4 [00:20<00:20, 10.0s/epoch]10:00:02 ERROR d2sr d2sr.train: "
        "the learner exited with 1; see d2s-s0/logs/learner.log\nd2s-s0: profile cpu (batch 32)\n"
    )
    # failed before it had a run directory: `d2sr train` refused the branch.
    (plan_dir / "d2sr-s0.out").write_text(
        "d2sr train: error: --branch-from prefix-s0: no checkpoint.pt there (not a finished d2sr run directory)\n"
    )
    # stopped: an earlier start failed, the last one ended on a stop.
    write_run(root / "prefix-s1", [30])
    (plan_dir / "prefix-s1.out").write_text(
        "10:00:00 ERROR d2sr d2sr.train: replay exited early; see prefix-s1/logs\n"
        "prefix-s1: profile cpu (batch 32)\nstopped; continue with: d2sr train --resume prefix-s1\n"
    )
    # stopped without a word (the machine went down): no error after its last start.
    write_run(root / "sparse-s1", [20, 40])
    (plan_dir / "sparse-s1.out").write_text(
        "sparse-s1: profile cpu (batch 32)\n10:00:00 WARNING d2sr d2sr.train: could not draw curve.png\n"
    )
    # pending: branches of the unfinished prefix; one was submitted to Slurm.
    (plan_dir / "dense-s1.job").write_text("4242\n")
    os.utime(root / "sparse-s0" / "metrics.csv", (time.time() - 5, time.time() - 5))
    before = every_file(root)

    assert print_status(cfg, plan(cfg)) == 0
    rows, summary = table(capsys.readouterr().out)

    assert every_file(root) == before  # read only: no file made, none touched
    states = {name: row["state"] for name, row in rows.items()}
    assert states == {
        "prefix-s0": "done", "prefix-s1": "stopped", "dense-s0": "done", "sparse-s0": "running", "d2s-s0": "failed",
        "d2sr-s0": "failed", "dense-s1": "pending", "sparse-s1": "stopped", "d2s-s1": "pending", "d2sr-s1": "pending",
    }  # fmt: skip
    done = rows["dense-s0"]
    assert (done["epoch"], done["test"], done["eval"], done["steps"], done["eta"]) == (
        "4/4",
        "0.40",
        "0.75",
        "400",
        "-",
    )
    assert done["commit"] == f"{'a' * 12},{'b' * 12}+dirty"
    assert (rows["prefix-s0"]["epoch"], rows["prefix-s0"]["eval"], rows["prefix-s0"]["commit"]) == (
        "2/2",
        "-",
        "a" * 12,
    )
    # Measured epoch times: 10 s a sparse-s0 epoch, 5 s of its next one gone; 30 s prefix-s1's one epoch.
    assert (rows["sparse-s0"]["epoch"], rows["sparse-s0"]["eta"]) == ("2/4", "0:00:15")
    assert (rows["prefix-s1"]["epoch"], rows["prefix-s1"]["eta"], rows["prefix-s1"]["note"]) == ("1/2", "0:00:30", "")
    assert (rows["sparse-s1"]["eta"], rows["sparse-s1"]["note"]) == ("0:00:40", "")
    # The error: the learner's own when the learner failed, else the command's last error line.
    assert rows["d2s-s0"]["note"] == "RuntimeError: CUDA out of memory"
    assert rows["d2sr-s0"]["note"].startswith("d2sr train: error: --branch-from prefix-s0: no checkpoint.pt")
    # Unmeasured runs borrow the experiment's median epoch time (10 s), marked `~`.
    assert (rows["d2sr-s0"]["epoch"], rows["d2sr-s0"]["eta"]) == ("-/4", "~0:00:20")
    assert (rows["dense-s1"]["note"], rows["dense-s1"]["eta"]) == ("after prefix-s1; slurm job 4242", "~0:00:20")
    assert rows["d2sr-s1"]["note"] == "after prefix-s1" and rows["d2sr-s1"]["steps"] == "-"
    # The rest, as the local launcher would run it: at most `parallel` at once, a branch after its prefix.
    assert summary == (
        f"10 runs: 2 done, 1 running, 2 stopped, 2 failed, 3 pending; "
        f"the rest in about {eta} (stopped and failed runs resumed, at --parallel {parallel})"
    )


def test_status_reads_each_run_as_it_was_started_and_names_the_options_that_differ(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A finished push-120 is done under `--status` with or without its protocol's flags: each
    run's epochs are its config.yaml's, not the command's (which once called all 21 "stopped")."""
    root = tmp_path / "push-120"
    write_run(root / "prefix-s0", [10.0 * e for e in range(1, 41)])
    write_run(root / "d2sr-s0", [400 + 10.0 * e for e in range(1, 81)], first_epoch=41, branch_from="prefix-s0")
    for name, epochs in (("prefix-s0", 40), ("d2sr-s0", 120)):
        config = yaml.safe_load((root / name / "config.yaml").read_text())
        config["train"].update(env="FetchPush-v4", epochs=epochs, switch_epoch=40)
        (root / name / "config.yaml").write_text(yaml.safe_dump(config))
    args = ["push-120", "--seeds", "1", "--root", str(root), "--variants", "d2sr"]

    rows, summary = status_now(args, capsys)
    assert {name: (row["state"], row["epoch"]) for name, row in rows.items()} == {
        "prefix-s0": ("done", "40/40"),
        "d2sr-s0": ("done", "120/120"),
    }
    assert summary == "2 runs: all done"

    cfg = parse_args(ExperimentConfig, [*args, "--epochs", "300", "--switch-epoch", "150"], prog="t")
    assert print_status(cfg, plan(cfg)) == 0
    out = capsys.readouterr().out
    rows, summary = table(out)
    assert rows["d2sr-s0"]["epoch"] == "120/120" and summary == "2 runs: all done"
    notes = [line for line in out.splitlines() if line.startswith("note: ")]
    assert notes == [
        "note: epochs: 1 run(s) started with 40 (options: 150); each run is shown as it was started",
        "note: epochs: 1 run(s) started with 120 (options: 300); each run is shown as it was started",
        "note: switch_epoch: 1 run(s) started with 40 (options: 150); each run is shown as it was started",
    ]


def status_of(args: list[str]) -> tuple[dict[str, dict[str, str]], str]:
    out = d2sr("experiment", *args, "--status", timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    return table(out.stdout)


def status_now(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[dict[str, dict[str, str]], str]:
    """`status_of` in this process: a fraction of a second instead of a command's start."""
    cfg = parse_args(ExperimentConfig, [*args], prog="t")
    capsys.readouterr()
    assert print_status(cfg, plan(cfg)) == 0
    return table(capsys.readouterr().out)


def commits_of(run_dir: Path) -> str:
    return ",".join(provenance.commits(run_files.starts(run_dir)))


@pytest.mark.slow
def test_status_of_a_real_experiment_while_it_runs_and_after_it_is_stopped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["ablation", "--seeds", "1", *tiny_args(tmp_path)]
    # Epochs of 6 episodes, 4 of them the prefix's: branches long enough to be caught mid-way by the stop.
    slower = tmp_path / "slower.toml"
    slower.write_text(TINY.replace("episodes_per_epoch = 2", "episodes_per_epoch = 6"))
    for flag, value in (("--epochs", "6"), ("--switch-epoch", "4"), ("--config", str(slower))):
        args[args.index(flag) + 1] = value
    root = tmp_path / "ablation"
    branches = ("d2s-s0", "d2s-recompute-s0", "d2s-reset-s0", "d2sr-s0")
    rows, summary = status_of(args)  # before anything ran: every run pending, no folder made
    assert {r["state"] for r in rows.values()} == {"pending"} and not root.exists()
    assert summary == "5 runs: 5 pending; ETA unknown until an epoch is measured"

    experiment = subprocess.Popen(
        [str(Path(sys.executable).parent / "d2sr"), "experiment", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        metrics = root / "prefix-s0" / "metrics.csv"
        wait_until(
            lambda: metrics.is_file() and len(metrics.read_text().splitlines()) == 2, 240, "the prefix's epoch 1"
        )
        # The run stands still while status reads it: on a fast machine the prefix's other three
        # epochs take less time than a status command's start.
        with frozen(experiment.pid):
            epochs = len(metrics.read_text().splitlines()) - 1
            rows, summary = status_now(args, capsys)
        prefix = rows["prefix-s0"]
        assert epochs < 4 and (prefix["state"], prefix["epoch"]) == ("running", f"{epochs}/4"), prefix
        assert int(prefix["steps"].replace(",", "")) >= 300
        assert prefix["commit"] == commits_of(root / "prefix-s0") and prefix["eta"].startswith("0:")
        assert float(prefix["test"]) >= 0.0
        for name in branches:  # waiting for the prefix; their time borrowed from its epoch
            assert (rows[name]["state"], rows[name]["note"], rows[name]["eta"][0]) == (
                "pending",
                "after prefix-s0",
                "~",
            )
        assert summary.startswith("5 runs: 1 running, 4 pending; the rest in about ")

        first = root / "d2s-s0" / "metrics.csv"
        wait_until(lambda: first.is_file(), 240, "d2s-s0's first epoch after the switch")
        experiment.send_signal(signal.SIGTERM)
        assert experiment.wait(120) == 0
    finally:
        if experiment.poll() is None:
            os.killpg(experiment.pid, signal.SIGKILL)
            experiment.wait()

    rows, summary = status_of(args)
    assert rows["prefix-s0"]["state"] == "done" and rows["prefix-s0"]["eta"] == "-"
    for name in branches:
        run_dir = root / name
        epochs = (
            len((run_dir / "metrics.csv").read_text().splitlines()) - 1 if (run_dir / "metrics.csv").is_file() else 0
        )
        row = rows[name]
        if not (run_dir / "config.yaml").is_file():  # never started: the stop came first
            assert (row["state"], row["epoch"], row["commit"]) == ("pending", "-/6", "-")
        elif epochs == 2:  # both epochs after the switch (5 and 6) trained before the stop
            assert (row["state"], row["epoch"]) == ("done", "6/6")
        else:  # stopped mid-way: its own epochs joined to the prefix's four
            assert (row["state"], row["epoch"], row["note"]) == ("stopped", f"{4 + epochs}/6" if epochs else "-/6", "")
            assert row["commit"] == commits_of(run_dir)
    assert rows["d2s-s0"]["state"] in ("stopped", "done")
    states = [row["state"] for row in rows.values()]
    counts = ", ".join(f"{states.count(s)} {s}" for s in ("done", "stopped", "pending") if s in states)
    assert summary.startswith(f"5 runs: {counts}; the rest in about "), summary  # nothing running, nothing failed
