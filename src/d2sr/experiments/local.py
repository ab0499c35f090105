"""The local launcher: up to --parallel `d2sr train` processes here, a branch once its prefix
has finished, each finished run evaluated beside the others."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections import Counter
from typing import Any

from d2sr.core import devices
from d2sr.core.run_dir import METRICS_FILE
from d2sr.core.shutdown import stop_on_signals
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
    run_curve,
    start_evaluation,
    start_train,
    train_argv,
    unfinished,
)


class LocalPool:
    """Up to `slots` `d2sr train` processes at a time, one tqdm bar each, fed from their metrics."""

    def __init__(self, cfg: ExperimentConfig) -> None:
        from tqdm import tqdm

        self.cfg = cfg
        self.root = cfg.experiment_dir
        self.slots = cfg.parallel
        self.threads = devices.learner_torch_threads("cpu", os.cpu_count() or 1, cfg.parallel)
        self.tqdm = tqdm
        self.running: dict[str, tuple[PlannedRun, subprocess.Popen, Any]] = {}
        self.seen: dict[str, tuple[int, int]] = {}
        """Per run, its metrics.csv's (mtime, size) when its bar was last set: a row a minute,
        read once, not the run's settings and curve every second (a few % of a core)."""

    def start(self, run: PlannedRun) -> None:
        proc = start_train(train_argv(self.cfg, run, self.threads), plan_file(self.root, run, ".out"))
        # A resumed or branched run starts its bar where it is, so the rate is its own.
        curve = run_curve(self.root / run.name)
        branched_at = int(self.cfg.switch.switch_epoch) if run.branch_from else 0
        done = int(curve.epoch[-1]) if curve is not None else branched_at
        bar = self.tqdm(total=run.epochs, initial=done, desc=run.name, unit="epoch", dynamic_ncols=True, leave=True)
        self.running[run.name] = (run, proc, bar)

    def poll(self) -> list[tuple[PlannedRun, int]]:
        """Runs that ended since the last poll, with exit codes; refreshes the bars."""
        done = []
        for name, (run, proc, bar) in list(self.running.items()):
            self._refresh(run, bar)
            code = proc.poll()
            if code is not None:
                bar.close()
                del self.running[name]
                done.append((run, code))
        return done

    def _refresh(self, run: PlannedRun, bar: Any) -> None:
        try:
            stat = (self.root / run.name / METRICS_FILE).stat()
        except OSError:
            return  # no epoch yet
        if self.seen.get(run.name) == (stat.st_mtime_ns, stat.st_size):
            bar.refresh()  # the elapsed time moves on
            return
        curve = run_curve(self.root / run.name)
        if curve is None:
            return
        self.seen[run.name] = (stat.st_mtime_ns, stat.st_size)
        bar.n = int(curve.epoch[-1])
        success = curve.test_success[-1]
        bar.set_postfix_str(f"success {success:.2f} steps {int(curve.env_steps[-1]):,}", refresh=True)

    def stop(self) -> None:
        for _, proc, _bar in self.running.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # the child checkpoints and stops its services
        for _, proc, bar in self.running.values():
            proc.wait()
            bar.close()
        self.running.clear()


def run_local(cfg: ExperimentConfig, runs: list[PlannedRun]) -> int:
    root = cfg.experiment_dir
    pool = LocalPool(cfg)
    pending = [r for r in runs if not kept(root, r)]
    failed: set[str] = set()
    retried: Counter[str] = Counter()  # this command's retries of each run (--retries)
    evaluations: dict[PlannedRun, subprocess.Popen] = {}  # light (one core for seconds): beside the runs
    for run in runs:  # kept runs a stop left unevaluated: now, while their checkpoints are here
        if needs_evaluation(cfg, run, runs):
            evaluations[run] = start_evaluation(cfg, run)
    stopping = threading.Event()
    restore_signals = stop_on_signals(stopping)
    try:
        while (pending or pool.running) and not stopping.is_set():
            for run in list(pending):
                if len(pool.running) >= pool.slots:
                    break
                if run.branch_from and run.branch_from in failed:
                    pending.remove(run)
                    failed.add(run.name)
                    continue
                if run.branch_from and not finished(root / run.branch_from, cfg.switch.switch_epoch):
                    continue  # its prefix is still training
                pending.remove(run)
                if (missing := prefix_missing(root, run)) is not None:
                    failed.add(run.name)
                    pool.tqdm.write(f"{run.name}: cannot start: {missing}")
                    continue
                pool.start(run)
            for run, code in pool.poll():
                if code != 0 or not finished(root / run.name, run.epochs):
                    if retryable(code) and retried[run.name] < cfg.retries and not stopping.is_set():
                        retried[run.name] += 1
                        total = count_retry(root, run)
                        pool.tqdm.write(f"{run.name}: failed (exit {code}); retry {total}, resuming it")
                        pending.insert(0, run)
                        continue
                    failed.add(run.name)
                    pool.tqdm.write(f"{run.name}: stopped (exit {code}); see {plan_file(root, run, '.out')}")
                elif needs_evaluation(cfg, run, runs):
                    evaluations[run] = start_evaluation(cfg, run)
            for run, proc in list(evaluations.items()):
                if proc.poll() is not None:
                    del evaluations[run]
                    if proc.returncode != 0:
                        pool.tqdm.write(f"{run.name}: evaluation failed; see {plan_file(root, run, '.evaluate.out')}")
            time.sleep(1.0)
    finally:
        pool.stop()
        for proc in evaluations.values():
            proc.wait()  # seconds: let them finish
        restore_signals()
    if stopping.is_set():
        print(f"stopped; run the same command again to resume ({root})")
        return 0
    return unfinished(failed)
