"""`d2sr train`: the embedded default. Replay, learner and actor workers run as local
processes that meet as Zenoh peers on loopback through a hub session in this process (no
router); everything lands in runs/<name>/."""

from __future__ import annotations

import dataclasses
import fcntl
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro
import zenoh

from d2sr.analysis.plots import plot_run
from d2sr.core import devices, provenance, tracking
from d2sr.core import run_dir as run_files
from d2sr.core.codec import CodecError, parse
from d2sr.core.config import (
    ActorConfig,
    ConfigError,
    EnvId,
    LearnerConfig,
    MethodSettings,
    ProfileChoice,
    RateSettings,
    ReplayConfig,
    ServiceConfig,
    SwitchSettings,
    parse_args,
    parse_overrides,
    resolve,
    settings_of,
    to_dict,
)
from d2sr.core.keys import Keys
from d2sr.core.logs import setup_logging
from d2sr.core.methods import DENSE, method, phase_name
from d2sr.core.run_dir import CONFIG_FILE, EPISODE_LOG, read_config
from d2sr.core.shutdown import child_env, stop_on_signals, stop_with_parent
from d2sr.core.tracking import TrackerName
from d2sr.core.transport import LOCAL_HUB, TransportError, open_session, subscribe
from d2sr.v1.learner_pb2 import LearnerMetrics

log = logging.getLogger("d2sr.train")


@dataclass
class TrainConfig(ServiceConfig, MethodSettings, RateSettings, SwitchSettings):
    """Train on this machine: one replay, one learner and `--actors` env workers.

    Examples:
      d2sr train --profile cpu                       # D2SR on FetchPush-v4, CPU-sized
      d2sr train --env FetchReach-v4 --epochs 10 --switch-epoch 5 --run reach
      d2sr train --method d2s --dense-reward r1 --seed 3 --run d2s-r1-s3
      d2sr train --config my.toml                    # [train] [learner] [replay] [actor] tables
      d2sr train --resume runs/reach                 # continue a stopped run
      d2sr train --branch-from runs/prefix --method d2s --run d2s-s0   # branch a dense prefix at the switch
    """

    section = "train"

    profile: ProfileChoice = "auto"
    """Preset: `paper` (batch 2048), `cpu` (batch 256); `auto`: paper with --device cuda, else cpu."""
    env: EnvId = "FetchPush-v4"
    """Gymnasium-Robotics Fetch env id."""
    seed: int = 0
    """Seed of the learner, the actors (seed + slot) and the sampler."""
    noise: float = 0.0
    """Noise experiment: uniform noise in [-x, x] on states (actors) and rewards (replay); paper 0.01."""
    actors: int = 2
    """Env worker processes."""
    device: str = "cpu"
    """Torch device of the learner: cpu, cuda, cuda:N or auto (a GPU if there is one)."""
    torch_threads: int | None = None
    """Learner torch threads (default: the cores less one for the actors and the replay, shared among parallel runs)."""
    branch_from: Path | None = None
    """A dense-phase prefix run to continue from (its checkpoint and episode log): a branch at the switch."""
    runs_dir: Path = Path("runs")
    """Where run directories are made."""
    resume: Path | None = None
    """Run directory to continue (its config is reused; flags given here override it)."""
    hub: str = LOCAL_HUB
    """Loopback endpoint of this process's hub session, which the services and `d2sr switch` connect to."""
    track: TrackerName | None = None
    """Track the run in TensorBoard (hparams beside tb/'s scalars), W&B or MLflow: config, commit, scalars each epoch, curve and evaluation."""
    overrides: Annotated[tuple[str, ...], tyro.conf.arg(name="set", metavar="TABLE.KEY=VALUE")] = ()
    """Any service setting, e.g. --set learner.batch_size=512 replay.her_k=8: over the --config file, under this command's flags."""

    def override_tables(self) -> dict[str, dict[str, Any]]:
        return self.parse(*self.overrides)

    def parse(self, *items: str, flag: str = "--set") -> dict[str, dict[str, Any]]:
        """`TABLE.KEY=VALUE` items as typed tables of this command's and the services' settings
        (errors name `flag`, the option that gave them)."""
        return parse_overrides(items, {"train": type(self), **SERVICE_CLASSES}, flag)

    def validate(self) -> None:
        super().validate()
        self.validate_switch()
        self.validate_rate()
        if self.actors <= 0 or self.noise < 0:
            raise ConfigError("actors must be > 0 and noise >= 0")
        try:  # here, not ten seconds later in the learner's log
            self.device = self.check_device(self.device)
        except devices.DeviceError as err:
            raise ConfigError(str(err)) from None
        if self.resume is not None:
            self._keep_the_runs_prefix()
        if self.torch_threads is not None and self.torch_threads <= 0:
            raise ConfigError(f"torch_threads must be > 0, got {self.torch_threads}")
        if self.track is not None:
            try:
                tracking.check_installed(self.track)
            except tracking.TrackingError as err:
                raise ConfigError(str(err)) from None
        if self.branch_from is not None:
            check_prefix(Path(self.branch_from), self)
        # The services' settings, overrides included, checked now rather than in their logs.
        service_configs(self, resuming=self.resume is not None)

    def check_device(self, name: str) -> str:
        """The device the learner will use, checked to exist on this machine (DeviceError)."""
        return devices.resolve(name)

    def check_service(self, service: ServiceConfig) -> None:
        """Validate one service's resolved config here (ConfigError): the services run on this machine."""
        service.validate()

    @property
    def run_dir(self) -> Path:
        return Path(self.resume) if self.resume is not None else self.runs_dir / self.run

    def _keep_the_runs_prefix(self) -> None:
        """A resumed branch goes on from the prefix it branched from, whatever settings file the
        resume reads (its replay reloads that prefix's episodes); ConfigError for another one."""
        path = Path(self.resume) / CONFIG_FILE
        if not path.is_file():
            raise ConfigError(f"--resume {self.resume}: no {CONFIG_FILE} there (not a d2sr run directory)")
        missing = run_files.missing_to_resume(Path(self.resume))
        if missing is not None:
            raise ConfigError(
                f"--resume {self.resume}: {missing}, so it cannot go on as the run it was; "
                "train it again under another --run (or move this folder away)"
            )
        recorded = (read_config(Path(self.resume)).get("train") or {}).get("branch_from")
        if self.branch_from is None:
            self.branch_from = Path(recorded) if recorded else None
        elif recorded is None or Path(self.branch_from).resolve() != Path(recorded).resolve():
            raise ConfigError(
                f"--resume {self.resume}: the run "
                + (f"branched from {recorded}" if recorded else "trained from scratch")
                + f"; it cannot go on from --branch-from {self.branch_from}"
            )


def check_prefix(prefix: Path, cfg: TrainConfig) -> None:
    """Refuse a --branch-from that this run cannot continue (ConfigError naming why)."""
    missing = run_files.missing_to_branch_from(prefix)
    if missing is not None:
        raise ConfigError(f"--branch-from {prefix}: {missing}; a branch needs a finished prefix with its large files")
    if method(cfg.method).initial_phase != DENSE:
        raise ConfigError(f"--branch-from: method {cfg.method!r} does not start dense, so it shares no prefix")
    train = read_config(prefix).get("train") or {}
    for name in ("env", "dense_reward", "noise", "seed", "target_clip", "updates_per_episode"):
        was, now = train.get(name), getattr(cfg, name)
        if was is not None and was != now:
            raise ConfigError(f"--branch-from {prefix}: the prefix has {name}={was!r}, this run {name}={now!r}")


def learner_threads(cores: int, runs: int) -> int:
    """Torch threads for each of `runs` learners on `cores` cores: one core stays with the actors
    and replays (at 40 updates per episode they use a small share of it), the rest is split."""
    return max(1, (cores - 1) // max(runs, 1))


@dataclass
class Services:
    replay: ReplayConfig
    learner: LearnerConfig
    actor: ActorConfig


SERVICE_CLASSES: dict[str, type[ServiceConfig]] = {
    "replay": ReplayConfig,
    "actor": ActorConfig,
    "learner": LearnerConfig,
}

TRAIN_FLAGS = {
    "updates_per_episode": "--updates-per-episode",
    "n": "--actors",
    "obs_noise": "--noise",
    "reward_noise": "--noise",
}
"""Service settings that `d2sr train` gives from a flag of another name."""


def service_configs(
    cfg: TrainConfig,
    *,
    resuming: bool,
    start: int = 0,
    sweep_point: Sequence[str] = (),
    check: Callable[[ServiceConfig], None] | None = None,
) -> Services:
    """The three services' configs: profile, config file and --set overrides, then this
    command's settings, validated. `start`: how many times the run was started before (the
    streams of d2sr.core.seeding). `sweep_point`: an experiment's --sweep settings over --set.
    `check`: how each service is validated (default: cfg.check_service, on this machine).
    ConfigError for an override of a setting this command gives (it would be lost) and for any
    bad setting, naming it and the option that gave it."""
    run_dir = cfg.run_dir
    overrides = cfg.override_tables()
    _, base = cfg.named_defaults()  # a named experiment's protocol, under the file and --set
    swept = cfg.parse(*sweep_point, flag="--sweep")
    for table, values in swept.items():
        overrides.setdefault(table, {}).update(values)
    common: dict[str, Any] = {
        "run": cfg.run,
        "connect": (cfg.hub,),
        "listen": (),
        "multicast": cfg.multicast,
        "zenoh_config": None,
        "mode": None,
        "log_level": cfg.log_level,
        "env": cfg.env,
        "seed": cfg.seed,
    }

    def build(cls: type[ServiceConfig], **own: Any) -> Any:
        section = cls.section
        lost = sorted(overrides.get(section, {}).keys() & (common.keys() | own.keys()))
        if lost:
            flag = "--sweep" if lost[0] in swept.get(section, {}) else "--set"
            raise ConfigError(
                f"{flag} {section}.{lost[0]}: d2sr train gives it; {_given_by_train(cfg, section, lost[0])}"
            )
        built = dataclasses.replace(
            resolve(cls, profile=cfg.profile, config_file=cfg.config, overrides=overrides, base=base),
            **common,
            **own,
            config=None,
        )
        try:
            (check or cfg.check_service)(built)
        except ConfigError as err:
            raise ConfigError(f"{section}: {err}") from None
        return built

    # A branch's replay starts with its prefix's episodes (each keeps its recorded phase).
    prefix_logs = sorted(Path(cfg.branch_from).glob("episodes*.mcap")) if cfg.branch_from else []
    own_logs = sorted(run_dir.glob("episodes*.mcap")) if resuming else []
    prefix_epoch = run_files.trained_epochs(Path(cfg.branch_from)) if cfg.branch_from else 0
    streams = {"start": start, "seed_stream": prefix_epoch}
    learner = build(
        LearnerConfig,
        **settings_of(cfg, MethodSettings),
        **settings_of(cfg, SwitchSettings),
        device=cfg.device,
        torch_threads=cfg.torch_threads or learner_threads(os.cpu_count() or 1, 1),
        out_dir=run_dir,
        resume=resuming,
        branch_from=cfg.branch_from,
    )
    return Services(
        replay=build(
            ReplayConfig,
            **settings_of(cfg, MethodSettings),
            **settings_of(cfg, RateSettings),
            **streams,
            reward_noise=cfg.noise,
            record=run_dir / EPISODE_LOG,
            load=(*prefix_logs, *own_logs),
        ),
        learner=learner,
        actor=build(ActorConfig, **streams, n=cfg.actors, obs_noise=cfg.noise),
    )


def _given_by_train(cfg: TrainConfig, section: str, name: str) -> str:
    """What to give instead of an override of a service setting `d2sr train` sets itself."""
    flag = TRAIN_FLAGS.get(name) or (f"--{name.replace('_', '-')}" if hasattr(cfg, name) else None)
    return f"use {flag}" if flag else "it comes from the run (its directory, hub and start)"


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
    return run_files.write_config(cfg.run_dir, data, [*earlier, record])


class Progress:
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
    progress = Progress(cfg, start_epoch, start_steps)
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


def cli(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    resume = _resume_dir(argv)
    if resume is not None and (resume / CONFIG_FILE).is_file() and "--config" not in argv:
        # A resumed run reuses its resolved settings; flags given now still override them.
        argv = ["--config", str(resume / CONFIG_FILE), *argv]
    cfg = parse_args(TrainConfig, argv, prog="d2sr train", description=TrainConfig.__doc__)
    setup_logging(cfg.log_level if cfg.log_level != "info" else "warning", "d2sr")
    sys.exit(train(cfg))


def _resume_dir(argv: list[str]) -> Path | None:
    for i, arg in enumerate(argv):
        if arg == "--resume" and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith("--resume="):
            return Path(arg.split("=", 1)[1])
    return None
