"""`d2sr train`'s settings (`TrainConfig`) and the three services' configs composed from them:
the profile, the config file and --set overrides, then this command's own settings, each
service's validated here (`service_configs`), before any process starts."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from d2sr.core import devices, tracking
from d2sr.core import run_dir as run_files
from d2sr.core.config import (
    ActorConfig,
    ConfigError,
    EnvId,
    Flat,
    LearnerConfig,
    MethodSettings,
    ProfileChoice,
    RateSettings,
    ReplayConfig,
    ServiceConfig,
    StreamSettings,
    SwitchSettings,
    group_of,
    parse_overrides,
    resolve,
    settings,
)
from d2sr.core.envs import make_env
from d2sr.core.methods import DENSE, method
from d2sr.core.plugins import PluginError, probe_reward
from d2sr.core.rewards import PluginReward, reward
from d2sr.core.run_dir import CONFIG_FILE, EPISODE_LOG, read_config
from d2sr.core.tracking import TrackerName
from d2sr.core.transport import LOCAL_HUB


@dataclass
class TrainConfig(ServiceConfig):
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

    # The settings groups it hands on to the services (`group_of`), flat like theirs: `--epochs`,
    # `train.epochs` (d2sr experiment's own help for four of them: experiments.config.PlannedRewards).
    switch: Annotated[SwitchSettings, Flat] = field(default_factory=SwitchSettings)
    """How long the run trains, when it switches and resets, how it clips TD targets (the learner's)."""
    rate: Annotated[RateSettings, Flat] = field(default_factory=RateSettings)
    """The rate the replay holds the learner to."""
    rewards: Annotated[MethodSettings, Flat] = field(default_factory=MethodSettings)
    """The run's method and dense reward (the replay's and the learner's)."""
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
    restart_budget: int = 5
    """Restarts of a service that died (a signal, a crash) allowed within 10 minutes; the next death stops the run, resumable. 0: none."""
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
        self.switch.validate_switch(self.env)
        self.rate.validate_rate()
        if self.actors <= 0 or self.noise < 0:
            raise ConfigError("actors must be > 0 and noise >= 0")
        if self.restart_budget < 0:
            raise ConfigError(f"restart_budget must be >= 0, got {self.restart_budget}")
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
        self._probe_dense_reward()

    def _probe_dense_reward(self) -> None:
        """A dense reward plug-in, called once on states from the env's own observation space
        before anything starts (ConfigError naming what is wrong with its result)."""
        dense = reward(self.rewards.dense_reward)
        if not isinstance(dense, PluginReward):
            return
        env = make_env(self.env)
        try:
            probe_reward(dense.plugin, env.observation_space)
        except PluginError as err:
            raise ConfigError(str(err)) from None
        finally:
            env.close()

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
    if method(cfg.rewards.method).initial_phase != DENSE:
        raise ConfigError(f"--branch-from: method {cfg.rewards.method!r} does not start dense, so it shares no prefix")
    train = read_config(prefix).get("train") or {}
    known = settings(type(cfg))
    for name in ("env", "dense_reward", "noise", "seed", "target_clip", "updates_per_episode"):
        was, now = train.get(name), known[name].get(cfg)
        if was is not None and was != now:
            raise ConfigError(f"--branch-from {prefix}: the prefix has {name}={was!r}, this run {name}={now!r}")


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
        "env_spec": cfg.env_spec,
        "seed": cfg.seed,
    }

    def build(cls: type[ServiceConfig], **own: Any) -> Any:
        section = cls.section
        given = {name for name, s in settings(cls).items() if (s.group or name) in common.keys() | own.keys()}
        lost = sorted(overrides.get(section, {}).keys() & given)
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
    learner = build(
        LearnerConfig,
        rewards=group_of(cfg, MethodSettings),
        switch=group_of(cfg, SwitchSettings),
        device=cfg.device,
        torch_threads=cfg.torch_threads or devices.learner_torch_threads(cfg.device, os.cpu_count() or 1, 1),
        out_dir=run_dir,
        resume=resuming,
        branch_from=cfg.branch_from,
    )
    return Services(
        replay=build(
            ReplayConfig,
            rewards=group_of(cfg, MethodSettings),
            rate=group_of(cfg, RateSettings),
            streams=StreamSettings(start=start, seed_stream=prefix_epoch),
            reward_noise=cfg.noise,
            record=run_dir / EPISODE_LOG,
            load=(*prefix_logs, *own_logs),
        ),
        learner=learner,
        actor=build(
            ActorConfig,
            streams=StreamSettings(start=start, seed_stream=prefix_epoch),
            n=cfg.actors,
            obs_noise=cfg.noise,
        ),
    )


def _given_by_train(cfg: TrainConfig, section: str, name: str) -> str:
    """What to give instead of an override of a service setting `d2sr train` sets itself."""
    flag = TRAIN_FLAGS.get(name) or (f"--{name.replace('_', '-')}" if name in settings(type(cfg)) else None)
    return f"use {flag}" if flag else "it comes from the run (its directory, hub and start)"
