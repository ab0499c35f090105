"""A run trained on this machine (`d2sr train`): the run directory locked and its config.yaml
written, a hub session opened, replay, learner and actors started as child processes that
connect to it, watched until the learner ends or a signal comes (a service that dies is
restarted: `supervisor`), then stopped learner first (it checkpoints), actors, replay; a
progress bar and curve.png fed by the learner's metrics."""

from __future__ import annotations

import dataclasses
import fcntl
import logging
import math
import os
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
from d2sr.core.config import LearnerConfig, ServiceConfig, to_dict
from d2sr.core.keys import Keys
from d2sr.core.methods import phase_name
from d2sr.core.plugins import ENV_GROUP, find
from d2sr.core.rewards import PluginReward, reward
from d2sr.core.shutdown import stop_on_signals, stop_with_parent
from d2sr.core.transport import TransportError, open_session, subscribe
from d2sr.training.config import Services, TrainConfig, service_configs
from d2sr.training.supervisor import SERVICES, RestartLedger, RestartPolicy, ServiceProcesses, Verdict, judge
from d2sr.v1.learner_pb2 import LearnerMetrics

log = logging.getLogger("d2sr.train")


def write_run_config(cfg: TrainConfig, services: Services, start: int, restart: dict[str, Any] | None = None) -> Path:
    """runs/<name>/config.yaml: the resolved settings of the command and every service, and
    what made each start of the run (the earlier starts' records are kept); `restart`: the
    supervisor's record of the services this start restarted and why."""
    train = {k: v for k, v in to_dict(cfg).items() if k not in ("config", "resume")}
    data = {"train": train, **{name: to_dict(getattr(services, name)) for name in ("replay", "learner", "actor")}}
    for section in data.values():
        section.pop("config", None)
    resumed = cfg.resume is not None or restart is not None
    earlier = run_files.starts(cfg.run_dir) if resumed else []
    record = provenance.collect(
        device=services.learner.device, start=start, resumed=resumed, branch_from=train["branch_from"]
    )
    if restart is not None:
        record[run_files.RESTART] = restart
    if plugins := plugins_of(cfg):
        record["plugins"] = plugins
    return run_files.write_config(cfg.run_dir, data, [*earlier, record])


def plugins_of(cfg: TrainConfig) -> dict[str, dict[str, str]]:
    """The plug-ins a start trained with, for its record: where each lives and its package's version."""
    plugins = {}
    if isinstance(dense := reward(cfg.rewards.dense_reward), PluginReward):
        plugins["dense_reward"] = dense.plugin.found.provenance()
    if cfg.env_spec is not None:
        plugins["env_spec"] = find(cfg.env_spec, ENV_GROUP, "--env-spec").provenance()
    return plugins


class ProgressBar:
    """The live progress bar, fed by LearnerMetrics, and curve.png refreshed every epoch."""

    def __init__(self, cfg: TrainConfig, start_epoch: int, start_steps: int) -> None:
        from tqdm import tqdm

        self.cfg = cfg
        self.bar = tqdm(total=cfg.switch.epochs, initial=start_epoch, unit="epoch", dynamic_ncols=True, desc=cfg.run)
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
            self.bar.n = min(m.epoch, self.cfg.switch.epochs)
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
        plot_run(cfg.run_dir, cfg.run_dir / "curve.png", title=f"{cfg.run}: {cfg.rewards.method}")
    except (OSError, ValueError) as err:
        log.warning("could not draw curve.png: %s", err)


def train(cfg: TrainConfig, policy: RestartPolicy | None = None) -> int:
    """Run `cfg` on this machine until its epochs are done or a signal comes; a dead service is
    restarted by `policy` (default: `cfg.restart_budget` within `RestartPolicy.window_s`)."""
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
        f"{cfg.run}: profile {cfg.profile} (batch {services.learner.batch_size}), {cfg.rate.updates_per_episode:g} updates "
        f"per episode, learner on {cfg.device} with {threads['learner']} torch thread(s) of {os.cpu_count()} cores"
    )
    processes = ServiceProcesses(run_dir / "logs", threads)
    processes.start(SERVICES, config_path)
    ledger = RestartLedger(policy or RestartPolicy(budget=cfg.restart_budget))
    stopping = threading.Event()
    restore_signals = stop_on_signals(stopping)
    stop_with_parent(stopping, log)  # started by `d2sr experiment`: go when it goes
    code = 0
    next_track = 0.0
    try:
        while not stopping.is_set():
            verdict = judge(processes.exited())
            if verdict.action == "done":
                break
            if verdict.action == "stop":
                log.error("%s; the run stops (see %s)", verdict.cause, run_dir / "logs")
                code = verdict.code
                break
            if verdict.action == "restart":
                if not ledger.allowed():
                    log.error(
                        "%s: the restart budget is spent (%d within %.0f min); the run stops",
                        verdict.cause,
                        ledger.policy.budget,
                        ledger.policy.window_s / 60,
                    )
                    code = 1
                    break
                if not _restart(cfg, processes, ledger, verdict, stopping):
                    break
            if tracker is not None and time.monotonic() >= next_track:  # here: trackers like one thread
                _track(tracker.epochs)
                next_track = time.monotonic() + 2.0
            time.sleep(0.2)
    finally:
        restore_signals()
        processes.stop()
        metrics_sub.undeclare()
        hub.close()
        progress.close()
    draw_curve(cfg)
    if tracker is not None:
        _track(tracker.finish)
    last = progress.last
    restarts = f", {ledger.total} service restart(s)" if ledger.total else ""
    if stopping.is_set():
        print(f"stopped; continue with: d2sr train --resume {run_dir}")
    elif code == 0 and last is not None:
        print(
            f"done: {last.epoch} epochs, {last.env_steps:,} env steps, test success {last.test_success:.2f}"
            f"{restarts}; results in {run_dir}"
        )
    elif code != 0:
        print(
            f"d2sr train: the run stopped{restarts}; see {run_dir / 'logs'}; continue with: d2sr train --resume {run_dir}"
        )
    return 0 if stopping.is_set() else code


def _restart(
    cfg: TrainConfig, processes: ServiceProcesses, ledger: RestartLedger, verdict: Verdict, stopping: threading.Event
) -> bool:
    """Start the services that died again, as a start of the run of its own (new random streams,
    config.yaml's record naming them and why), after the ledger's backoff; False if a stop came
    meanwhile."""
    delay = ledger.delay_s()
    ledger.record()
    epoch, _ = run_files.trained(cfg.run_dir)
    log.warning(
        "%s at epoch %d; restarting %s in %.1f s (%d of %d allowed within %.0f min)",
        verdict.cause,
        epoch,
        ", ".join(verdict.services),
        delay,
        ledger.recent(),
        ledger.policy.budget,
        ledger.policy.window_s / 60,
    )
    if stopping.wait(delay):
        return False
    start = run_files.next_start(cfg.run_dir)
    services = service_configs(cfg, resuming=True, start=start)
    if "learner" in verdict.services and not checkpoint_exists(cfg.run_dir, services.learner):
        services.learner = dataclasses.replace(services.learner, resume=False)  # died before its first epoch end
    record = {"services": list(verdict.services), "cause": verdict.cause, "epoch": epoch}
    config_path = write_run_config(cfg, services, start, restart=record)
    processes.start(verdict.services, config_path)
    return True


def checkpoint_exists(run_dir: Path, learner: LearnerConfig) -> bool:
    """Whether a restarted learner has a state to resume: its own checkpoint, or a branch's prefix."""
    return (run_dir / run_files.CHECKPOINT_FILE).is_file() or learner.branch_from is not None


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
