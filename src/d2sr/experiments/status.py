"""`d2sr experiment NAME --status`: each planned run's state and progress, read from the run
directories and `.plan/` only (no Zenoh, nothing written), so it works while the experiment
runs, after a stop, and on a Slurm login node.

States, decided in this order:

- done: the run (joined to its prefix) has trained its planned epochs.
- running: a live `d2sr train` holds the run directory's `.lock` (an flock, `d2sr.training.local`):
  a shared non-blocking flock on it fails. (Across machines this needs a file system whose flock
  locks all nodes see: NFS, Lustre mounted with `flock`.)
- pending: no run started yet (no `config.yaml`), and none failed to start; a branch whose prefix
  is not done is pending too.
- failed or stopped: started, not done, not running. How its last start ended decides, from its
  console output `.plan/<run>.out` (every start appends to it): the lines after the last
  `stopped; ...` or `done: ...` line that `d2sr train` prints when it ends cleanly. None there
  (the file ends with such a line), or none of them an error: stopped (by Ctrl-C, SIGTERM, a
  Slurm time limit, or killed without a word); run the command again to resume it. One of them an
  error (an ERROR log line, a `d2sr train:` message, a Python exception): failed. The error
  shown is that start's last error line, or the last line of `logs/learner.log` when the learner
  is what failed and that line is an error. Without a `.out` (a run started by hand), the last
  line of `logs/learner.log` decides alone. A run that never got a `config.yaml` is failed
  when its `.out` shows such an error (e.g. a refused `--branch-from`).

Epoch time: the median of the run's last epochs' wall times (metrics.csv's `wall_time_s`,
cumulative); a run with none measured borrows the median of the experiment's (shown with `~`).
"""

from __future__ import annotations

import dataclasses
import re
import statistics
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from d2sr.analysis.results import read_evaluation
from d2sr.core import provenance
from d2sr.core import run_dir as run_files
from d2sr.core.run_dir import Curve, lock_held
from d2sr.experiments.config import ExperimentConfig
from d2sr.experiments.plans import PlannedRun
from d2sr.experiments.runs import plan_file, retries_done, run_curve
from d2sr.experiments.slurm import recorded_job
from d2sr.experiments.tables import EXPERIMENTS

State = Literal["done", "running", "stopped", "failed", "pending"]
STATES: tuple[State, ...] = ("done", "running", "stopped", "failed", "pending")
LEARNER_LOG = Path("logs") / "learner.log"
EPOCHS_MEASURED = 5
"""The epoch time is the median of this many last epochs (the first epoch of a start includes it)."""

_BAR = re.compile(r"^\S+:\s+\d+%\|[^|]*\|[^\[\]]*\[[^\]]*\]")  # a tqdm bar's refresh; a log line may follow it
_ENDED = ("stopped; ", "done: ")  # what `d2sr train` prints last when a start ends cleanly
# d2sr.core.python_logging' format: "%H:%M:%S LEVEL [service] logger: message"
_LOG_ERROR = re.compile(r"^\S+ (?:ERROR|CRITICAL) (?:\S+ )?[\w.]+: ")
_COMMAND_ERROR = ("d2sr train: ", "d2sr: error")  # `d2sr train`'s own messages are all errors
_TRACEBACK = "Traceback (most recent call last):"


@dataclass(frozen=True)
class RunStatus:
    """One planned run as its files show it."""

    run: PlannedRun
    state: State
    epoch: int | None
    """Epochs trained, a branch's counted from epoch 1 of its prefix (None: none yet)."""
    test_success: float | None
    """The last tested epoch's test success (an epoch cut short by a stop has none)."""
    evaluation: float | None
    """evaluation.json's success_rate."""
    env_steps: int | None
    commits: tuple[str, ...]
    """The commits its starts ran (provenance.commits)."""
    epoch_s: float | None
    """Its measured seconds per epoch."""
    since_epoch_s: float
    """Seconds since its last epoch ended (metrics.csv's age)."""
    note: str = ""
    """The error of a failed run; what a pending one waits for; the Slurm job it was submitted as."""

    def epochs_left(self, runs: Sequence[PlannedRun]) -> int:
        if self.state == "done":
            return 0
        if self.epoch is not None:
            return max(self.run.epochs - self.epoch, 0)
        prefix = next((r for r in runs if r.name == self.run.branch_from), None)
        return self.run.epochs - (prefix.epochs if prefix is not None else 0)


def _lines(path: Path) -> list[str] | None:
    """The file's lines that say something (tqdm refreshes and blank lines dropped, indentation
    kept); None when it is absent."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return None
    lines = (_BAR.sub("", line).rstrip() for line in re.split(r"[\r\n]+", text))
    return [line for line in lines if line.strip()]


def _errors(lines: Sequence[str]) -> list[tuple[int, str]]:
    """(index, message) of each line that reports an error: an ERROR/CRITICAL log line (its
    message), a `d2sr train:` message, a Python traceback's exception line (the first
    unindented line after it; a KeyboardInterrupt is a stop, not an error)."""
    found = []
    in_traceback = False
    for i, line in enumerate(lines):
        text = line.strip()
        if text.startswith(_TRACEBACK):
            in_traceback = True
        elif in_traceback:
            if line[:1].isspace():
                continue  # a frame or its source line
            in_traceback = False
            if not text.startswith("KeyboardInterrupt"):
                found.append((i, text))
        elif _LOG_ERROR.match(text):
            found.append((i, _LOG_ERROR.sub("", text)))  # without time, level and logger
        elif text.startswith(_COMMAND_ERROR):
            found.append((i, text))
    return found


def error_lines(lines: Sequence[str]) -> list[str]:
    """The errors the lines report (see _errors)."""
    return [text for _, text in _errors(lines)]


def _ends_in_error(lines: Sequence[str]) -> str | None:
    """The last line's error, when it reports one."""
    found = _errors(lines)
    return found[-1][1] if found and found[-1][0] == len(lines) - 1 else None


def last_start_error(root: Path, run: PlannedRun) -> str | None:
    """The error the run's last start ended with, or None when it ended without one (see the
    module's docstring)."""
    out = _lines(plan_file(root, run, ".out"))
    cause = _ends_in_error(_lines(Path(root) / run.name / LEARNER_LOG) or [])
    if out is None:
        return cause
    ended = max((i for i, line in enumerate(out) if line.strip().startswith(_ENDED)), default=-1)
    errors = error_lines(out[ended + 1 :])
    if not errors:
        return None
    return cause if cause and "learner" in errors[-1] else errors[-1]


def _epoch_s(curve: Curve) -> float | None:
    """The median wall time of the run's own last epochs (None where metrics.csv has none)."""
    if curve.wall_time_s is None:
        return None
    start = max(curve.prefix_rows - 1, 0)  # a branch's wall time continues its prefix's
    walls = curve.wall_time_s[start:]
    steps = np.diff(walls) if curve.prefix_rows else np.diff(walls, prepend=0.0)
    steps = steps[np.isfinite(steps) & (steps > 0)][-EPOCHS_MEASURED:]
    return float(np.median(steps)) if len(steps) else None


RECORDED = ("env", "epochs", "switch_epoch")
"""A started run's own settings that `--status` reads from its config.yaml, not the command's."""


def recorded(run_dir: Path) -> dict[str, Any]:
    """The RECORDED settings the run was started with ({} before it started, or unreadable)."""
    try:
        train = run_files.read_config(run_dir).get("train") or {}
    except ValueError:
        return {}
    return {key: train[key] for key in RECORDED if key in train}


def as_started(root: Path, run: PlannedRun) -> PlannedRun:
    """The planned run with the epochs its config.yaml says it was started with: a run is done
    when it has trained those, whatever this command's options say."""
    epochs = recorded(Path(root) / run.name).get("epochs")
    return dataclasses.replace(run, epochs=int(epochs)) if isinstance(epochs, int) else run


def differences(cfg: ExperimentConfig, runs: Sequence[PlannedRun]) -> list[str]:
    """'setting: N runs started with X' for each RECORDED setting where started runs differ
    from what this command's options plan (a prefix's epochs are the switch epoch)."""
    planned: dict[str, dict[str, Any]] = {}
    for run in runs:
        settings = recorded(cfg.experiment_dir / run.name)
        own = {"env": cfg.env, "epochs": run.epochs, "switch_epoch": cfg.switch.switch_epoch * run.backstop}
        for key, value in settings.items():
            if key in own and value != own[key] and not (key == "switch_epoch" and run.method == "dense"):
                planned.setdefault(key, {}).setdefault(f"{value} (options: {own[key]})", []).append(run.name)
    return [
        f"{key}: {len(names)} run(s) started with {text}"
        for key, values in planned.items()
        for text, names in values.items()
    ]


def run_status(root: Path, run: PlannedRun, done: set[str]) -> RunStatus:
    """The run's state and progress (its epochs as it was started); `done`: the names of the
    runs already found done (its prefix among them, if it is)."""
    run = as_started(root, run)
    run_dir = Path(root) / run.name
    curve = run_curve(run_dir)
    epoch = int(curve.epoch[-1]) if curve is not None else None
    try:
        commits = tuple(provenance.commits(run_files.starts(run_dir)))
    except ValueError:
        commits = ("?",)
    try:
        evaluation = read_evaluation(run_dir / run_files.EVALUATION_FILE).success_rate
    except ValueError:
        evaluation = None
    metrics = run_dir / run_files.METRICS_FILE
    try:
        since = max(time.time() - metrics.stat().st_mtime, 0.0)
    except OSError:
        since = 0.0
    job = recorded_job(root, run)
    note = ""
    if epoch is not None and epoch >= run.epochs:
        state: State = "done"
    elif lock_held(run_dir):
        state = "running"
    elif not (run_dir / run_files.CONFIG_FILE).is_file():
        error = last_start_error(root, run)
        state = "failed" if error else "pending"
        note = error or (f"after {run.branch_from}" if run.branch_from and run.branch_from not in done else "")
    else:
        error = last_start_error(root, run)
        state = "failed" if error else "stopped"
        note = error or ""
    if job and state != "done":
        note = f"{note}; slurm job {job}" if note else f"slurm job {job}"
    if retries := retries_done(root, run):
        note = f"{note}; retried {retries}x" if note else f"retried {retries}x"
    tested = curve.test_success[np.isfinite(curve.test_success)] if curve is not None else []
    return RunStatus(
        run=run,
        state=state,
        epoch=epoch,
        test_success=float(tested[-1]) if len(tested) else None,
        evaluation=evaluation,
        env_steps=int(curve.env_steps[-1]) if curve is not None else None,
        commits=commits,
        epoch_s=_epoch_s(curve) if curve is not None else None,
        since_epoch_s=since,
        note=note,
    )


def experiment_status(root: Path, runs: Sequence[PlannedRun]) -> list[RunStatus]:
    """Every planned run's status, in plan order (a prefix before its branches)."""
    done: set[str] = set()
    statuses = []
    for run in runs:
        status = run_status(root, run, done)
        if status.state == "done":
            done.add(run.name)
        statuses.append(status)
    return statuses


def typical_epoch_s(statuses: Sequence[RunStatus]) -> float | None:
    """The median measured epoch time of the experiment's runs (None: none measured yet)."""
    measured = [s.epoch_s for s in statuses if s.epoch_s is not None]
    return statistics.median(measured) if measured else None


def time_left(status: RunStatus, runs: Sequence[PlannedRun], typical: float | None) -> float | None:
    """Seconds the run still needs at its epoch time (or the experiment's); from now for a running run."""
    epoch_s = status.epoch_s if status.epoch_s is not None else typical
    if status.state == "done":
        return 0.0
    if epoch_s is None:
        return None
    left = status.epochs_left(runs) * epoch_s
    return max(left - status.since_epoch_s, 0.0) if status.state == "running" and status.epoch is not None else left


def experiment_eta(statuses: Sequence[RunStatus], runs: Sequence[PlannedRun], slots: int) -> float | None:
    """Seconds until every run is done, started as the local launcher starts them: in plan
    order, at most `slots` at once, a branch once its prefix is done; the running ones first,
    then the rest (stopped and failed runs resumed). None while some run's time is unknown."""
    typical = typical_epoch_s(statuses)
    need = {s.run.name: time_left(s, runs, typical) for s in statuses}
    if any(t is None for t in need.values()):
        return None
    ends = {s.run.name: 0.0 for s in statuses if s.state == "done"}
    active = {s.run.name: float(need[s.run.name] or 0.0) for s in statuses if s.state == "running"}
    queue = [s.run for s in statuses if s.state not in ("done", "running")]
    now = 0.0
    while queue or active:
        for run in list(queue):
            if len(active) >= max(slots, 1):
                break
            if run.branch_from and run.branch_from not in ends:
                continue  # its prefix has not finished by now
            queue.remove(run)
            active[run.name] = now + float(need[run.name] or 0.0)
        if not active:
            return None  # a branch whose prefix is not planned: cannot happen for a plan()
        name = min(active, key=active.__getitem__)
        now = active.pop(name)
        ends[name] = now
    return now


def duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def table(statuses: Sequence[RunStatus], runs: Sequence[PlannedRun]) -> list[str]:
    """One aligned line per run, under a header."""
    typical = typical_epoch_s(statuses)
    rows = [["run", "state", "epoch", "test", "eval", "steps", "commit", "eta", "note"]]
    for s in statuses:
        left = time_left(s, runs, typical)
        borrowed = s.epoch_s is None and left is not None and s.state != "done"
        rows.append(
            [
                s.run.name,
                s.state,
                f"{s.epoch if s.epoch is not None else '-'}/{s.run.epochs}",
                _number(s.test_success),
                _number(s.evaluation),
                f"{s.env_steps:,}" if s.env_steps is not None else "-",
                ",".join(s.commits) or "-",
                "-" if s.state == "done" else ("~" if borrowed else "") + duration(left),
                s.note,
            ]
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    return [
        ("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=False)) + "  " + row[-1]).rstrip()
        for row in rows
    ]


def summary(statuses: Sequence[RunStatus], runs: Sequence[PlannedRun], cfg: ExperimentConfig) -> str:
    """Counts per state and the whole experiment's ETA at the planned parallelism."""
    counts = Counter(s.state for s in statuses)
    states = ", ".join(f"{counts[state]} {state}" for state in STATES if counts[state])
    if cfg.launcher == "local":
        slots, how = cfg.parallel, f"at --parallel {cfg.parallel}"
    else:
        slots, how = len(runs), "with every job running at once"
    if counts["done"] == len(statuses):
        return f"{len(statuses)} runs: all done"
    eta = experiment_eta(statuses, runs, slots)
    rest = "stopped and failed runs resumed, " if counts["stopped"] or counts["failed"] else ""
    when = (
        f"the rest in about {duration(eta)} ({rest}{how})"
        if eta is not None
        else "ETA unknown until an epoch is measured"
    )
    return f"{len(statuses)} runs: {states}; {when}"


def print_status(cfg: ExperimentConfig, runs: Sequence[PlannedRun]) -> int:
    root = cfg.experiment_dir
    statuses = experiment_status(root, runs)
    print(f"{cfg.experiment} ({EXPERIMENTS[cfg.experiment].figure}) on {cfg.env}: {len(runs)} runs in {root}")
    for line in differences(cfg, runs):
        print(f"note: {line}; each run is shown as it was started")
    runs = [status.run for status in statuses]  # as started
    for line in table(statuses, runs):
        print(line)
    print(summary(statuses, runs, cfg))
    return 0
