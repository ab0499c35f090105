"""One planned run on disk and as a command: whether it finished, its `d2sr train` command
with its settings file under `.plan/`, and its evaluation once it finished."""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
from collections.abc import Collection, Sequence
from pathlib import Path

import yaml

from d2sr.core.run_dir import (
    CONFIG_FILE,
    EVALUATION_FILE,
    Curve,
    lock_held,
    missing_to_branch_from,
    missing_to_resume,
    read_run_curve,
)
from d2sr.core.shutdown import child_env
from d2sr.experiments.config import ExperimentConfig
from d2sr.experiments.plans import PlannedRun
from d2sr.experiments.reuse import planned_settings

log = logging.getLogger("d2sr.experiment")

PLAN_DIR = ".plan"
"""Under the experiment folder, per run: its resolved settings (<run>.yaml), the console output of
its every start (<run>.out), of its evaluation (<run>.evaluate.out), the Slurm job it was last
submitted as (<run>.job) and how often a failure of it was retried (<run>.retries)."""


def plan_file(root: Path, run: PlannedRun, suffix: str) -> Path:
    """<root>/.plan/<run><suffix>: `.yaml`, `.out`, `.evaluate.out` or `.job`."""
    return Path(root) / PLAN_DIR / f"{run.name}{suffix}"


def run_curve(run_dir: Path) -> Curve | None:
    """The run's metrics joined to its prefix's (run_dir.read_run_curve); None while it has no
    epoch, or when its files cannot be read."""
    try:
        return read_run_curve(run_dir)
    except (OSError, ValueError, IndexError):
        return None


def finished(run_dir: Path, epochs: int) -> bool:
    """Whether the run (joined to its prefix) has trained `epochs` epochs."""
    curve = run_curve(run_dir)
    return curve is not None and len(curve.epoch) > 0 and int(curve.epoch[-1]) >= epochs


def kept(root: Path, run: PlannedRun) -> bool:
    """Whether the run has finished, which it then says; a launcher leaves it alone."""
    if finished(root / run.name, run.epochs):
        print(f"{run.name}: finished, kept")
        return True
    return False


def unfinished(failed: Collection[str]) -> int:
    """Say which runs did not finish, if any; the launcher's exit status (1, or 0: none)."""
    if not failed:
        return 0
    print(f"{len(failed)} run(s) did not finish: {', '.join(sorted(failed))}; run the same command again to resume")
    return 1


def prefix_missing(root: Path, run: PlannedRun) -> str | None:
    """Why a branch cannot start from its finished prefix (None: it can, or it is no branch):
    the prefix's checkpoint and episode logs stay on the machine that trained it."""
    if not run.branch_from:
        return None
    missing = missing_to_branch_from(root / run.branch_from)
    if missing is None:
        return None
    return (
        f"its prefix {run.branch_from} has {missing}; a branch starts from its checkpoint and episode logs "
        "(copy them from the machine that trained it, or move the prefix away to train it again)"
    )


def is_prefix(run: PlannedRun, runs: Sequence[PlannedRun]) -> bool:
    return any(r.branch_from == run.name for r in runs)


# --- retries ---------------------------------------------------------------------------------

REFUSED = 2
"""`d2sr train`'s exit status for settings it refuses: a retry would be refused the same way."""


def retryable(code: int) -> bool:
    """Whether a run whose `d2sr train` ended with `code` (and did not finish) may be resumed
    by a retry: not after 0 (it stopped on a signal: an operator's stop) nor after a refusal."""
    return code not in (0, REFUSED)


def retries_done(root: Path, run: PlannedRun) -> int:
    """The retries of the run so far, over every `d2sr experiment` that launched it (.plan/<run>.retries)."""
    try:
        return int(plan_file(root, run, ".retries").read_text().strip() or 0)
    except (OSError, ValueError):
        return 0


def count_retry(root: Path, run: PlannedRun) -> int:
    """Count one more retry of the run; the count so far."""
    count = retries_done(root, run) + 1
    path = plan_file(root, run, ".retries")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"{count}\n")
    return count


# --- one run as a `d2sr train` command ------------------------------------------------------


def train_argv(cfg: ExperimentConfig, run: PlannedRun, threads: int | None) -> list[str]:
    """The `d2sr train` arguments of one run: its settings in a YAML file beside the runs, so
    nothing is lost in quoting."""
    root = cfg.experiment_dir
    settings = plan_file(root, run, ".yaml")
    settings.parent.mkdir(parents=True, exist_ok=True)
    settings.write_text(yaml.safe_dump(planned_settings(cfg, run, threads), sort_keys=False))
    argv = ["--config", str(settings), "--profile", cfg.profile, "--run", run.name, "--runs-dir", str(root)]
    run_dir = root / run.name
    # A run that is training (its lock held) may lack its first checkpoint yet: `d2sr train`
    # refuses it as in use, and it is not moved from under that process.
    if (
        (run_dir / CONFIG_FILE).is_file()
        and not lock_held(run_dir)
        and (missing := missing_to_resume(run_dir)) is not None
    ):
        aside = set_aside(root, run)
        log.warning("%s: cannot be resumed (%s); moved to %s, and it starts again", run.name, missing, aside)
    if (run_dir / CONFIG_FILE).is_file():
        argv += ["--resume", str(run_dir)]  # a resumed branch keeps its own prefix
    elif run.branch_from:
        argv += ["--branch-from", str(root / run.branch_from)]
    return argv


def set_aside(root: Path, run: PlannedRun) -> Path:
    """Move a run directory that cannot go on (run_dir.missing_to_resume: e.g. its small files
    committed, its checkpoint and episodes left on another machine) to .plan/<run>.set-aside-<k>,
    so the run starts again and nothing of the old one is deleted."""
    aside = plan_file(root, run, ".set-aside-1")
    k = 1
    while aside.exists():
        k += 1
        aside = plan_file(root, run, f".set-aside-{k}")
    aside.parent.mkdir(parents=True, exist_ok=True)
    (root / run.name).rename(aside)
    return aside


def free_hub() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def start_train(argv: Sequence[str], out: Path, *, own_session: bool = True) -> subprocess.Popen:
    """`d2sr train ARGV` in the background with a hub port of its own, its console output
    appended to `out` (unbuffered, so the file shows it as it happens). `own_session`: Ctrl-C
    and signals to this process's group do not reach it (this process stops it, in order);
    a Slurm job keeps it in its own group, so that Slurm's signals reach it."""
    out.parent.mkdir(parents=True, exist_ok=True)
    # Beside the plan, not in the run directory: `d2sr train` refuses a non-empty new run dir.
    handle = open(out, "ab")  # noqa: SIM115 - handed to the child
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "d2sr.cli.main", "train", *argv, "--hub", free_hub()],
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=child_env({"PYTHONUNBUFFERED": "1"}),  # a run stops should this process die, however it dies
            start_new_session=own_session,
        )
    finally:
        handle.close()


# --- evaluation of finished runs ------------------------------------------------------------


def needs_evaluation(cfg: ExperimentConfig, run: PlannedRun, runs: Sequence[PlannedRun]) -> bool:
    """A finished run that is no prefix and has no evaluation.json yet, when --evaluate-episodes asks."""
    run_dir = cfg.experiment_dir / run.name
    return (
        cfg.evaluate_episodes > 0
        and not is_prefix(run, runs)
        and not (run_dir / EVALUATION_FILE).is_file()
        and finished(run_dir, run.epochs)
    )


def start_evaluation(cfg: ExperimentConfig, run: PlannedRun) -> subprocess.Popen:
    """`d2sr evaluate RUN --episodes N --ship` in the background (every run on the same seeds);
    its output beside the plan."""
    out = plan_file(cfg.experiment_dir, run, ".evaluate.out")
    out.parent.mkdir(parents=True, exist_ok=True)
    handle = open(out, "ab")  # noqa: SIM115 - the child's
    try:
        command = [sys.executable, "-m", "d2sr.cli.main", "evaluate", str(cfg.experiment_dir / run.name)]
        return subprocess.Popen(
            [*command, "--episodes", str(cfg.evaluate_episodes), "--ship"],
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=child_env(),
            start_new_session=True,
        )
    finally:
        handle.close()


def evaluate_finished(cfg: ExperimentConfig, runs: Sequence[PlannedRun]) -> list[str]:
    """Evaluate every finished run that needs it, one after another; the names that failed."""
    return [run.name for run in runs if needs_evaluation(cfg, run, runs) and start_evaluation(cfg, run).wait() != 0]
