"""A run trained on this machine (`d2sr train`): the run directory locked and its config.yaml
written, a hub session opened, replay, learner and actors started as child processes that
connect to it, watched until the learner ends or a signal comes, then stopped learner first
(it checkpoints), actors, replay; a progress bar and curve.png fed by the learner's metrics."""

from __future__ import annotations

import fcntl
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from d2sr.analysis.plots import plot_run
from d2sr.core import provenance, tracking
from d2sr.core import run_dir as run_files
from d2sr.core.codec import CodecError, parse
from d2sr.core.config import ServiceConfig, to_dict
from d2sr.core.keys import Keys
from d2sr.core.methods import phase_name
from d2sr.core.plugins import ENV_GROUP, find
from d2sr.core.rewards import PluginReward, reward
from d2sr.core.shutdown import child_env, stop_on_signals, stop_with_parent
from d2sr.core.transport import TransportError, open_session, subscribe
from d2sr.training.config import Services, TrainConfig, service_configs
from d2sr.v1.learner_pb2 import LearnerMetrics

log = logging.getLogger("d2sr.train")


def write_run_config(cfg: TrainConfig, services: Services, start: int) -> Path:
    """runs/<name>/config.yaml: the resolved settings of the command and every service, and
    what made each start of the run (the earlier starts' records are kept)."""
    train = {k: v for k, v in to_dict(cfg).items() if k not in ("config", "resume")}
    data = {"train": train, **{name: to_dict(getattr(services, name)) for name in ("replay", "learner", "actor")}}
    for section in data.values():
        section.pop("config", None)
    earlier = run_files.starts(cfg.run_dir) if cfg.resume is not None else []
    record = provenance.collect(
        device=services.learner.device, start=start, resumed=cfg.resume is not None, branch_from=train["branch_from"]
    )
    if plugins := plugins_of(cfg):
        record["plugins"] = plugins
    return run_files.write_config(cfg.run_dir, data, [*earlier, record])


def plugins_of(cfg: TrainConfig) -> dict[str, dict[str, str]]:
    """The plug-ins a start trained with, for its record: where each lives and its package's version."""
    plugins = {}
    if isinstance(dense := reward(cfg.dense_reward), PluginReward):
        plugins["dense_reward"] = dense.plugin.found.provenance()
    if cfg.env_spec is not None:
        plugins["env_spec"] = find(cfg.env_spec, ENV_GROUP, "--env-spec").provenance()
    return plugins


class ProgressBar:
    """The live progress bar, fed by LearnerMetrics, and curve.png refreshed every epoch."""

    def __init__(self, cfg: TrainConfig, start_epoch: int, start_steps: int) -> None:
        from tqdm import tqdm

        self.cfg = cfg
        self.bar = tqdm(total=cfg.epochs, initial=start_epoch, unit="epoch", dynamic_ncols=True, desc=cfg.run)
        self.lock = threading.Lock()
        self.last: LearnerMetrics | None = None
        self._t0 = time.monotonic()
        self._steps0 = start_steps

    def on_metrics(self, sample: zenoh.Sample) -> None:
        try:
            m = parse(LearnerMetrics, sample.payload.to_bytes())
        except CodecError as err:
            log.warning("ignoring bad learner metrics: %s", err)
            return
        with self.lock:
            rate = (m.env_steps - self._steps0) / max(time.monotonic() - self._t0, 1e-6)
            self.bar.n = min(m.epoch, self.cfg.epochs)
            success = "n/a" if math.isnan(m.test_success) else f"{m.test_success:.2f}"
            self.bar.set_postfix_str(
                f"steps {m.env_steps:,} ({rate:,.0f}/s) success {success} phase {phase_name(m.phase)}", refresh=True
            )
            self.last = m
        draw_curve(self.cfg)

    def close(self) -> None:
        self.bar.close()


def draw_curve(cfg: TrainConfig) -> None:
    """curve.png of the run from its metrics.csv; a failure is a warning, training goes on."""
    try:
        plot_run(cfg.run_dir, cfg.run_dir / "curve.png", title=f"{cfg.run}: {cfg.method}")
    except (OSError, ValueError) as err:
        log.warning("could not draw curve.png: %s", err)


def _start(module: str, config_path: Path, threads: int, log_path: Path) -> subprocess.Popen:
    log_file = open(log_path, "ab")  # noqa: SIM115 - handed to the child
    # Thread pools sized per process, so the services never oversubscribe the cores.
    pools = {name: str(threads) for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    try:
        return subprocess.Popen(
            [sys.executable, "-m", module, "--config", str(config_path)],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=child_env({**pools, "PYTHONUNBUFFERED": "1"}),  # they stop should this process die
            start_new_session=True,  # Ctrl-C reaches this process only; it stops the services in order
        )
    finally:
        log_file.close()


def _stop(name: str, proc: subprocess.Popen, timeout_s: float) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        log.warning("%s did not stop within %.0f s; killing it", name, timeout_s)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def train(cfg: TrainConfig) -> int:
    resuming = cfg.resume is not None
    run_dir = cfg.run_dir
    if not resuming and run_dir.exists() and any(run_dir.iterdir()):
        print(
            f"d2sr train: {run_dir} exists; continue it with `d2sr train --resume {run_dir}` or pick --run NAME",
            file=sys.stderr,
        )
        return 2
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    lock = _lock(run_dir)
    if lock is None:
        print(f"d2sr train: {run_dir} is in use by another d2sr train; wait for it or stop it first", file=sys.stderr)
        return 2
    start = run_files.next_start(run_dir) if resuming else 0
    services = service_configs(cfg, resuming=resuming, start=start)
    config_path = write_run_config(cfg, services, start)

    try:
        hub = open_session(ServiceConfig(listen=(cfg.hub,), multicast=cfg.multicast))
    except TransportError as err:
        print(f"d2sr train: {err}; is another `d2sr train` running? pick another --hub endpoint", file=sys.stderr)
        return 1
    tracker = _start_tracking(cfg)

    start_epoch, start_steps = run_files.trained(run_dir) if resuming else (0, 0)
    progress = ProgressBar(cfg, start_epoch, start_steps)
    metrics_sub = subscribe(hub, Keys(cfg.run).metrics, progress.on_metrics)
    threads = {"replay": 1, "learner": services.learner.torch_threads or 1, "actor": 1}
    print(
        f"{cfg.run}: profile {cfg.profile} (batch {services.learner.batch_size}), {cfg.updates_per_episode:g} updates "
        f"per episode, learner on {cfg.device} with {threads['learner']} torch thread(s) of {os.cpu_count()} cores"
    )
    procs = {
        name: _start(f"d2sr.{name}.main", config_path, threads[name], run_dir / "logs" / f"{name}.log")
        for name in ("replay", "learner", "actor")
    }
    stopping = threading.Event()
    restore_signals = stop_on_signals(stopping)
    stop_with_parent(stopping, log)  # started by `d2sr experiment`: go when it goes
    code = 0
    next_track = 0.0
    try:
        while not stopping.is_set():
            learner_code = procs["learner"].poll()
            if learner_code is not None:
                code = learner_code
                if learner_code != 0:
                    log.error("the learner exited with %s; see %s", learner_code, run_dir / "logs" / "learner.log")
                break
            dead = [n for n in ("replay", "actor") if procs[n].poll() is not None]
            if dead:
                log.error("%s exited early; see %s", ", ".join(dead), run_dir / "logs")
                code = 1
                break
            if tracker is not None and time.monotonic() >= next_track:  # here: trackers like one thread
                _track(tracker.epochs)
                next_track = time.monotonic() + 2.0
            time.sleep(0.2)
    finally:
        restore_signals()
        # The learner first (it checkpoints on SIGTERM), then the actors, then the replay.
        for name in ("learner", "actor", "replay"):
            _stop(name, procs[name], 30.0)
        metrics_sub.undeclare()
        hub.close()
        progress.close()
    draw_curve(cfg)
    if tracker is not None:
        _track(tracker.finish)
    last = progress.last
    if stopping.is_set():
        print(f"stopped; continue with: d2sr train --resume {run_dir}")
    elif code == 0 and last is not None:
        print(
            f"done: {last.epoch} epochs, {last.env_steps:,} env steps, test success {last.test_success:.2f}; "
            f"results in {run_dir}"
        )
    return 0 if stopping.is_set() else code


def _start_tracking(cfg: TrainConfig) -> tracking.Tracker | None:
    """The run's tracker, started (None without --track, or when it fails: training goes on)."""
    if cfg.track is None:
        return None
    try:
        tracker = tracking.open_tracker(cfg.track, cfg.run_dir)
        tracker.start()
    except Exception as err:  # a tracker's own failure (network, store) must not stop a run
        log.error("--track %s could not start, training untracked: %s", cfg.track, err)
        return None
    return tracker


def _track(step: Any) -> None:
    try:
        step()
    except Exception as err:  # as above
        log.error("tracking failed: %s", err)


def _lock(run_dir: Path) -> Any:
    """An exclusive lock on the run directory for this process's life (None if another holds
    it), so two commands never train into one run."""
    handle = open(run_dir / run_files.LOCK_FILE, "a")  # noqa: SIM115 - held until the process exits
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        return None
    return handle
