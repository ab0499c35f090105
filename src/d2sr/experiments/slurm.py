"""The submitit launchers: one job per run.

`--launcher slurm` submits every run that has not finished and returns: prefixes and runs
trained from scratch at once, each branch with `--dependency=afterok:<its prefix's job>` (and
`--kill-on-invalid-dep=yes`), so Slurm starts it once the prefix's job has succeeded and
cancels it when that job fails. A job fails when its run did not reach its epochs. No process
waits on the login node; `d2sr experiment ... --status` follows the runs, and `d2sr report
ROOT` (or the same command again, which keeps finished runs and leaves queued jobs alone) makes
the report once they are done.

`--launcher submitit-local` runs the same jobs here through submitit's LocalExecutor, which has
no dependencies: it submits the runs that can start, waits for them, then their branches.
"""

from __future__ import annotations

import getpass
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from d2sr.core import devices
from d2sr.experiments.config import ExperimentConfig
from d2sr.experiments.plans import PlannedRun
from d2sr.experiments.runs import (
    count_retry,
    finished,
    kept,
    needs_evaluation,
    plan_file,
    prefix_missing,
    retryable,
    start_evaluation,
    start_train,
    train_argv,
    unfinished,
)

SQUEUE_TIMEOUT_S = 60.0


class SlurmError(RuntimeError):
    """Slurm could not say which of the experiment's jobs are still queued."""


def last_line(err: Exception) -> str:
    """An error's last line: submitit's carry the job's whole traceback, or sbatch's output."""
    return (str(err).strip().splitlines() or [type(err).__name__])[-1]


def train_job(cfg: ExperimentConfig, run: PlannedRun, runs: Sequence[PlannedRun], argv: list[str], threads: int) -> int:
    """What a job runs, on its node: the run's `d2sr train ARGV` (its learner on `threads` torch
    threads), its output appended to .plan/<run>.out as a local run's is, resumed up to
    --retries times when it fails; then, when --evaluate-episodes asks, its evaluation. Raises
    when the run did not reach its epochs, so the job fails and no branch starts from an
    unfinished prefix."""
    root = cfg.experiment_dir
    out = plan_file(root, run, ".out")
    code = start_train(argv, out, own_session=False).wait()  # Slurm's signals reach it (a stop at the time limit)
    for _ in range(cfg.retries):
        if finished(root / run.name, run.epochs) or not retryable(code):
            break
        print(f"{run.name}: d2sr train exited with {code}; retry {count_retry(root, run)}, resuming it")
        code = start_train(train_argv(cfg, run, threads), out, own_session=False).wait()
    if code != 0 or not finished(root / run.name, run.epochs):
        raise RuntimeError(f"{run.name} did not finish (d2sr train exited with {code}); see {out}")
    if needs_evaluation(cfg, run, runs) and start_evaluation(cfg, run).wait() != 0:
        print(f"{run.name}: evaluation failed; see {plan_file(root, run, '.evaluate.out')}")
    return code


def executor(cfg: ExperimentConfig, after: str | None = None) -> Any:
    """A submitit executor for one run's job; `after`: the job id it must wait for (Slurm only)."""
    import submitit

    folder = cfg.experiment_dir / "submitit" / "%j"
    if cfg.launcher != "slurm":
        local = submitit.LocalExecutor(folder=folder)
        local.update_parameters(timeout_min=cfg.slurm_time_min)
        return local
    slurm = submitit.AutoExecutor(folder=folder, cluster="slurm")
    slurm.update_parameters(
        timeout_min=cfg.slurm_time_min,
        cpus_per_task=cfg.slurm_cpus,
        gpus_per_node=cfg.slurm_gpus,
        mem_gb=cfg.slurm_mem_gb,
        nodes=1,
        tasks_per_node=1,
        name=f"d2sr-{cfg.experiment}",
    )
    if cfg.slurm_partition:
        slurm.update_parameters(slurm_partition=cfg.slurm_partition)
    if after is not None:
        # sbatch --dependency=afterok:<id>: start once that job succeeded; cancel when it cannot.
        slurm.update_parameters(
            slurm_dependency=f"afterok:{after}", slurm_additional_parameters={"kill-on-invalid-dep": "yes"}
        )
    return slurm


def recorded_job(root: Path, run: PlannedRun) -> str | None:
    """The Slurm job the run was last submitted as (.plan/<run>.job), if any."""
    try:
        return plan_file(root, run, ".job").read_text().strip() or None
    except OSError:
        return None


def queued_jobs(cfg: ExperimentConfig, runs: Sequence[PlannedRun]) -> dict[str, str]:
    """The runs whose last job Slurm still lists (pending, running, completing), with its id:
    submitted by an earlier call and not done yet, so not to be submitted again. SlurmError
    when squeue cannot say."""
    recorded = {run.name: job for run in runs if (job := recorded_job(cfg.experiment_dir, run))}
    if not recorded:
        return {}
    command = ["squeue", "--noheader", "--format=%i", f"--user={getpass.getuser()}"]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=SQUEUE_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired) as err:
        raise SlurmError(
            f"cannot ask Slurm which of the experiment's jobs are queued ({' '.join(command)}: {err})"
        ) from None
    if done.returncode != 0:
        raise SlurmError(f"{' '.join(command)} failed: {done.stderr.strip() or f'exit {done.returncode}'}")
    listed = set(done.stdout.split())
    return {name: job for name, job in recorded.items() if job in listed}


def submit_slurm(cfg: ExperimentConfig, runs: list[PlannedRun]) -> int:
    """Submit every run not finished nor still queued, branches after their prefix's job, and
    return without waiting (0: all submitted)."""
    root = cfg.experiment_dir
    try:
        executor(cfg)  # submitit's own checks (srun on PATH) before anything is submitted
        queued = queued_jobs(cfg, runs)
    except RuntimeError as err:  # SlurmError, or submitit finding no srun
        print(f"d2sr experiment: error: --launcher slurm: {err}", file=sys.stderr)
        return 2
    threads = devices.learner_torch_threads("cpu", cfg.slurm_cpus, 1)
    jobs: dict[str, str] = {}
    failed: list[str] = []
    for run in runs:
        if kept(root, run):
            continue
        if run.name in queued:
            jobs[run.name] = queued[run.name]
            print(f"{run.name}: still queued as job {queued[run.name]}, not submitted again")
            continue
        after = jobs.get(run.branch_from) if run.branch_from else None
        if run.branch_from and after is None and not finished(root / run.branch_from, cfg.switch.switch_epoch):
            failed.append(run.name)
            print(f"{run.name}: not submitted, its prefix {run.branch_from} was not")
            continue
        if after is None and (missing := prefix_missing(root, run)) is not None:
            failed.append(run.name)
            print(f"{run.name}: not submitted: {missing}")
            continue
        try:
            job = executor(cfg, after).submit(train_job, cfg, run, runs, train_argv(cfg, run, threads), threads)
        except Exception as err:  # sbatch refused it: say so, go on with the others
            failed.append(run.name)
            print(f"{run.name}: submission failed: {last_line(err)}")
            continue
        jobs[run.name] = job.job_id
        plan_file(root, run, ".job").write_text(f"{job.job_id}\n")
        print(
            f"{run.name}: submitted as job {job.job_id}" + (f", starts after job {after} (its prefix)" if after else "")
        )
    if jobs:
        print(
            f"{len(jobs)} job(s) in Slurm's queue for {root}; not waiting for them. Follow them with the same "
            f"command and --status; once they are done, `d2sr report {root}` (or the same command again) "
            "draws the figure and report.md"
        )
    if failed:
        print(f"{len(failed)} run(s) not submitted: {', '.join(failed)}; run the same command again to submit them")
        return 1
    return 0


def run_submitit_local(cfg: ExperimentConfig, runs: list[PlannedRun]) -> int:
    """The jobs through submitit's LocalExecutor, here, in waves: the runs that can start, then,
    once they are done, the branches of every prefix that finished."""
    root = cfg.experiment_dir
    threads = devices.learner_torch_threads("cpu", os.cpu_count() or 1, 1)
    local = executor(cfg)
    failed: set[str] = set()
    pending = [r for r in runs if not kept(root, r)]
    while pending:
        wave = [r for r in pending if not r.branch_from or finished(root / r.branch_from, cfg.switch.switch_epoch)]
        for run in list(wave):
            if (missing := prefix_missing(root, run)) is not None:
                print(f"{run.name}: cannot start: {missing}")
                failed.add(run.name)
                wave.remove(run)
                pending.remove(run)
        blocked = [r for r in pending if r.branch_from in failed]
        if not wave:
            failed |= {r.name for r in pending}
            break
        jobs = [(run, local.submit(train_job, cfg, run, runs, train_argv(cfg, run, threads), threads)) for run in wave]
        for run, job in jobs:
            print(f"{run.name}: submitted as job {job.job_id}")
        for run, job in jobs:
            try:
                code = job.result()
            except Exception as err:  # a job that failed or was cancelled: say so, keep the others
                print(f"{run.name}: job {job.job_id} failed: {last_line(err)}")
                code = 1
            if code != 0 or not finished(root / run.name, run.epochs):
                failed.add(run.name)
        pending = [r for r in pending if r not in wave and r not in blocked]
        failed |= {r.name for r in blocked}
    return unfinished(failed)


def run_submitit(cfg: ExperimentConfig, runs: list[PlannedRun]) -> int:
    """One job per run through submitit: `--launcher slurm` submits them all and returns,
    `submitit-local` runs them here and waits."""
    try:
        import submitit  # noqa: F401 - only whether it is installed
    except ImportError:
        print(f"d2sr experiment: --launcher {cfg.launcher} needs submitit: pip install 'd2sr[slurm]'", file=sys.stderr)
        return 2
    return submit_slurm(cfg, runs) if cfg.launcher == "slurm" else run_submitit_local(cfg, runs)
