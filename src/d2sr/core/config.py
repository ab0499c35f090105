"""One typed config per service, with the paper's defaults (docs/design.md §4) and a `cpu` profile.

Precedence, lowest first: the dataclass defaults (the paper), the profile, the config file
(TOML or YAML), `--set TABLE.KEY=VALUE` overrides (`d2sr train`, `d2sr experiment`), the
command's own flags. A config file may be flat (keys of one service) or hold tables `common`,
`replay`, `actor`, `learner`, `train`; unknown tables and keys are errors, in a file and in
`--set` alike.
"""

from __future__ import annotations

import dataclasses
import socket
import sys
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, get_type_hints

import tyro
import yaml

from d2sr.core import devices
from d2sr.core.envs import ENVS, UnknownEnvError, env_spec
from d2sr.core.keys import KeyNameError, check_chunk
from d2sr.core.methods import METHODS
from d2sr.core.plugins import PluginError, load_env_spec
from d2sr.core.rewards import reward
from d2sr.core.target_clip import TargetClipMode
from d2sr.core.trigger import (
    BACKSTOPPED_TRIGGERS,
    DEFAULT_SWITCH_SAMPLES,
    PlateauIndicator,
    SamplesKind,
    SwitchTrigger,
)

Profile = Literal["paper", "cpu"]
ProfileChoice = Literal["auto", "paper", "cpu"]
"""What a command takes: `auto` is `paper` on CUDA and `cpu` otherwise."""
# The choices come from the tables themselves (Literal of a tuple = Literal of its items), so
# a new method, reward or env is a flag choice without a second list to keep in step.
MethodName = Literal[tuple(METHODS)]  # type: ignore[valid-type]
DenseReward = str
"""A dense reward's name: the table's (r1-r4) or a plug-in's (MODULE:NAME, or an entry point NAME)."""
EnvId = str
"""An env id of the table (d2sr.core.envs.ENVS), or of an --env-spec plug-in."""
DEFAULT_ENV = "FetchPush-v4"
LogLevel = Literal["debug", "info", "warning", "error"]

# Paper profile = the dataclass defaults. `cpu` sizes the update for a 2-core machine. The
# replay's rate limiter counts the learner's batches, so the paper's 40 updates per episode
# stay 40 whatever the batch, and the replay needs no profile of its own.
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "cpu": {
        "learner": {"batch_size": 256},
        "train": {"actors": 2},
    },
}


def auto_profile(device: str) -> Profile:
    """The profile `auto` stands for: the paper's batch 2048 on a GPU (a `cuda` device, or
    `auto` where there is one), the cpu profile otherwise."""
    if device == "auto":
        device = devices.resolve(device)
    return "paper" if devices.is_cuda(device) else "cpu"


MAX_WARMUP_UPDATES = 10_000_000
"""Most warm-up updates a reset may ask the replay for: more than days of training on a GPU, so a
larger number is a mistake that would pause the actors for good (the replay refuses it too)."""

SECTIONS = ("common", "replay", "actor", "learner", "train")
RECORDS = ("provenance",)
"""Tables of a run's config.yaml that record what happened, not settings: skipped when it is read as settings."""


class ConfigError(ValueError):
    pass


@dataclass
class TransportSettings:
    """How a process meets the others on Zenoh: its config file, mode and endpoints."""

    zenoh_config: Path | None = None
    """Zenoh JSON5 config file (routers, ACL credentials, TLS); flags below override it."""
    mode: Literal["peer", "client"] | None = None
    """Zenoh mode (default: the Zenoh config's, else peer)."""
    connect: tuple[str, ...] = ()
    """Zenoh endpoints to connect to, e.g. tcp/10.0.0.1:7447 (a router)."""
    listen: tuple[str, ...] = ()
    """Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    multicast: bool = True
    """Zenoh multicast scouting; --no-multicast turns it off (tests, routed deployments), and peers then need --connect."""

    def validate_transport(self) -> None:
        if self.zenoh_config is not None and not Path(self.zenoh_config).is_file():
            raise ConfigError(f"Zenoh config file not found: {self.zenoh_config}")
        for endpoint in (*self.connect, *self.listen):
            if "/" not in endpoint:
                raise ConfigError(
                    f"invalid Zenoh endpoint {endpoint!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447"
                )


@dataclass
class ServiceConfig(TransportSettings):
    """Settings every service shares: run name, profile, config file, Zenoh transport."""

    section: ClassVar[str] = "common"

    run: str = "default"
    """Run name: the `<run>` chunk of every key expression."""
    profile: ProfileChoice = "auto"
    """Preset: `paper` (the paper's settings), `cpu` (the learner's batch 256, sized for a CPU) or `auto` (`paper` on a CUDA device, else `cpu`)."""
    config: Path | None = None
    """TOML or YAML file of settings; command-line flags override it."""
    log_level: LogLevel = "info"
    """Logging level."""
    env_spec: str | None = None
    """A goal-conditioned Gymnasium env the table does not know: its EnvSpec as MODULE:NAME, or an
    installed package's entry point NAME (group d2sr.envs); the env is then its id (docs/design.md §1)."""

    def override_tables(self) -> dict[str, dict[str, Any]]:
        """Settings given as `--set` overrides, by table (a command that takes them says so)."""
        return {}

    def profile_device(self) -> str:
        """The device whose profile `--profile auto` stands for: the learner's."""
        return str(getattr(self, "device", "cpu"))

    def named_defaults(self) -> tuple[Profile | None, dict[str, dict[str, Any]]]:
        """A profile and tables of settings that this command's choice brings, under the config
        file's and the flags' (a named experiment's protocol); none here."""
        return None, {}

    def validate(self) -> None:
        """Raise ConfigError naming the first bad setting."""
        try:
            check_chunk(self.run, "run name")
        except KeyNameError as err:
            raise ConfigError(str(err)) from None
        self.validate_transport()
        self.validate_env_spec()

    def validate_env_spec(self) -> None:
        """Load the --env-spec plug-in into the env table (its env the run's: --env, if given, must
        be that env); ConfigError naming what is wrong with it."""
        if self.env_spec is None:
            return
        try:
            spec, _ = load_env_spec(self.env_spec)
        except PluginError as err:
            raise ConfigError(str(err)) from None
        env = getattr(self, "env", spec.env_id)
        if env in (None, DEFAULT_ENV) and hasattr(self, "env"):
            self.env = spec.env_id  # type: ignore[attr-defined]
        elif env != spec.env_id:
            raise ConfigError(f"--env {env} is not the env of --env-spec {self.env_spec} ({spec.env_id})")


def _check_env(env: str | None) -> None:
    if env is not None:
        try:
            env_spec(env)
        except UnknownEnvError as err:
            raise ConfigError(str(err)) from None


def _positive(cfg: object, *names: str) -> None:
    for name in names:
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"{name} must be > 0, got {getattr(cfg, name)}")


def _non_negative(cfg: object, *names: str) -> None:
    for name in names:
        if not getattr(cfg, name) >= 0:
            raise ConfigError(f"{name} must be >= 0, got {getattr(cfg, name)}")


@dataclass
class MethodSettings:
    """The run's method and dense reward: the replay rewards by them, the learner switches by
    them, `d2sr train` gives both the same (defined here once)."""

    method: MethodName = "d2sr"
    """Method of the paper's table: dense, sparse, d2s, d2s-recompute, d2s-reset, d2sr."""
    dense_reward: DenseReward = "r3"
    """Dense reward before the switch: r1 -d2, r2 -d1-d2, r3 (1-tanh d1)+(1-tanh d2), r4 1-d1-d2; or
    a plug-in, MODULE:NAME or an installed package's entry point NAME (docs/design.md §1)."""

    def validate_dense_reward(self) -> None:
        """Refuse a dense reward that is not in the table, or a plug-in that does not load."""
        if self.dense_reward == "sparse":
            raise ConfigError("dense_reward 'sparse' is the sparse reward; for Sparse all the way use --method sparse")
        try:
            reward(self.dense_reward)
        except ValueError as err:  # PluginError included
            raise ConfigError(str(err)) from None


@dataclass
class RateSettings:
    """How many updates the learner makes of each episode: the replay's rate limiter holds it."""

    updates_per_episode: float = 40.0
    """Learner updates (batches of `batch_size`) per inserted episode (paper: 40), whatever the batch size."""

    def validate_rate(self) -> None:
        _non_negative(self, "updates_per_episode")


@dataclass
class SwitchSettings:
    """How long the learner trains, when it switches and resets, and how it clips TD targets."""

    epochs: int = 300
    """Epochs to train; an epoch is `episodes_per_epoch` inserted episodes (the paper: 50), counted after the replay's prefill to its minimum size."""
    switch_epoch: int = 150
    """Epoch after which the switching methods switch (0: only on `d2sr switch`); the plateau trigger's backstop."""
    switch_trigger: SwitchTrigger = "epoch"
    """When to switch: `epoch` at --switch-epoch (the paper), `plateau` when the dense phase stops improving, `samples` once the buffer holds --switch-samples useful episodes, `command` only on `d2sr switch`."""
    min_switch_epoch: int = 0
    """Fewest epochs before the plateau or samples trigger may switch."""
    switch_samples: int = DEFAULT_SWITCH_SAMPLES
    """Samples trigger: switch once the dense phase has stored this many episodes of --switch-samples-kind (default: from push-120's dense prefixes, docs/design.md)."""
    switch_samples_kind: SamplesKind = "moved"
    """Samples trigger: count episodes that `moved` the object (not FetchReach) or `reached` the goal."""
    plateau_smooth: int = 1
    """Plateau: judge the moving mean of the indicator over this many epochs (1: each epoch's own value)."""
    plateau_epochs: int = 10
    """Plateau: this many epochs without a gain of more than --plateau-delta over the best before them."""
    plateau_delta: float = 0.02
    """Plateau: the smallest gain of the indicator that counts."""
    plateau_indicator: PlateauIndicator = "success"
    """Plateau indicator: test `success` (higher is better) or mean final `distance` (lower is better)."""
    resets: int = 1
    """Most network resets in all (paper: 1, at the switch); more reset again whenever the sparse phase plateaus."""
    reset_plateau_epochs: int = 0
    """Plateau window of those later resets (0: --plateau-epochs); the sparse phase may take far longer to show progress."""
    reset_warmup_updates: int = 0
    """After each network reset, train this many updates on the kept buffer with the actors paused (paper: 0)."""
    target_clip: TargetClipMode = "reward"
    """TD target clip: `reward` each transition's own reward's return range, `sparse` all to [-1/(1-gamma), 0] (the authors' code), `none`."""

    def validate_switch(self) -> None:
        _positive(self, "epochs", "plateau_epochs", "switch_samples", "plateau_smooth")
        _non_negative(
            self,
            "switch_epoch",
            "min_switch_epoch",
            "plateau_delta",
            "resets",
            "reset_plateau_epochs",
            "reset_warmup_updates",
        )
        if self.reset_warmup_updates > MAX_WARMUP_UPDATES:
            raise ConfigError(
                f"reset_warmup_updates must be at most {MAX_WARMUP_UPDATES:,}, got {self.reset_warmup_updates:,}"
            )
        backstopped = self.switch_trigger in BACKSTOPPED_TRIGGERS and self.switch_epoch > 0
        if backstopped and self.min_switch_epoch > self.switch_epoch:
            # The backstop would switch before the minimum, the one thing the minimum forbids.
            raise ConfigError(
                f"min_switch_epoch ({self.min_switch_epoch}) must not exceed switch_epoch ({self.switch_epoch}), "
                f"the {self.switch_trigger} trigger's backstop"
            )
        env = getattr(self, "env", None)
        moves = self.switch_trigger == "samples" and self.switch_samples_kind == "moved"
        if moves and env in ENVS and not env_spec(env).has_object:
            raise ConfigError(f"switch_samples_kind 'moved' needs an object to move; {env} has none (use 'reached')")
        if 0 < self.reset_plateau_epochs < self.plateau_epochs:
            # A shorter window would reset within --plateau-epochs of the last switch or reset.
            raise ConfigError(
                f"reset_plateau_epochs must be 0 (as plateau_epochs) or >= plateau_epochs ({self.plateau_epochs}), "
                f"got {self.reset_plateau_epochs}"
            )


@dataclass
class StreamSettings:
    """Which start of which run a random stream belongs to (d2sr.core.seeding): `d2sr train`
    sets both for the actors and the replay, so neither a resume nor a branch draws again."""

    start: int = 0
    """How many times this run was started before (0 fresh, 1 after the first resume, ...)."""
    seed_stream: int = 0
    """A branch's start epoch (0 from scratch), so it does not draw its prefix's streams again."""

    def validate_streams(self) -> None:
        _non_negative(self, "start", "seed_stream")


def settings_of(cfg: object, group: type) -> dict[str, Any]:
    """The values of one settings group's fields in `cfg` (to hand them on to a service)."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(group)}


@dataclass
class ReplayConfig(ServiceConfig, MethodSettings, RateSettings, StreamSettings):
    """d2sr-replay: stores raw episodes, computes rewards on read (HER), rate-limits, logs MCAP."""

    section: ClassVar[str] = "replay"

    env: EnvId | None = None
    """Env of the run; default: taken from the first valid episode."""
    capacity: int = 1_000_000
    """Capacity in transitions; whole episodes are evicted oldest first."""
    her_k: int = 4
    """HER 'future' ratio k: a goal is relabelled with probability 1 - 1/(1+k)."""
    reward_noise: float = 0.0
    """Noise experiment: uniform noise in [-x, x] added to every reward read."""
    min_size_to_sample: int = 1000
    """Stored transitions before the first sample is served."""
    error_buffer: float | None = None
    """Rate limiter slack, in learner updates (default: 4 episodes' worth plus one)."""
    rate_limit: bool = True
    """Apply the rate limiter, updates_per_episode batches per inserted episode (off: sample whenever min size is met)."""
    max_batch_size: int = 8192
    """Largest batch a sample request may ask for."""
    max_payload_bytes: int = 16 * 1024 * 1024
    """Larger payloads are rejected unread."""
    record: Path | None = None
    """Append every accepted episode to this MCAP file."""
    load: tuple[Path, ...] = ()
    """MCAP logs to preload at start (a restarted replay comes back with its data)."""
    id: str = "0"
    """Replay id in its liveliness token alive/replay/<id>."""
    seed: int = 0
    """Seed of the sampler."""

    def validate(self) -> None:
        super().validate()
        _check_env(self.env)
        self.validate_dense_reward()
        _positive(self, "capacity", "max_batch_size", "max_payload_bytes")
        self.validate_rate()
        self.validate_streams()
        _non_negative(self, "her_k", "reward_noise", "min_size_to_sample")
        for path in self.load:
            if not Path(path).is_file():
                raise ConfigError(f"--load: no such MCAP file: {path}")
        try:
            check_chunk(self.id, "replay id")
        except KeyNameError as err:
            raise ConfigError(str(err)) from None


@dataclass
class ActorConfig(ServiceConfig, StreamSettings):
    """d2sr-actor: N worker processes step Fetch envs and publish whole episodes."""

    section: ClassVar[str] = "actor"

    env: EnvId = DEFAULT_ENV
    """Gymnasium-Robotics Fetch env id."""
    n: int = 2
    """Number of env worker processes."""
    seed: int = 0
    """The run's seed; each worker's streams come from (seed, slot, start, restarts, seed stream)."""
    id_prefix: str | None = None
    """Actor ids are <id_prefix>-<slot> (default: this host's name)."""
    action_noise: float = 0.2
    """Std of the Gaussian exploration noise, in units of the action range."""
    random_eps: float = 0.3
    """Share of uniformly random actions."""
    obs_noise: float = 0.0
    """Noise experiment: uniform noise in [-x, x] added to observation and achieved goal."""
    max_restart_backoff_s: float = 10.0
    """Longest wait before restarting a crashed worker (back-off doubles from 0.5 s)."""

    def validate(self) -> None:
        super().validate()
        _check_env(self.env)
        _positive(self, "n", "max_restart_backoff_s")
        self.validate_streams()
        _non_negative(self, "action_noise", "obs_noise", "seed")
        if not 0.0 <= self.random_eps <= 1.0:
            raise ConfigError(f"random_eps must be in [0, 1], got {self.random_eps}")
        if self.id_prefix is not None:
            try:
                check_chunk(self.id_prefix, "actor id prefix")
            except KeyNameError as err:
                raise ConfigError(str(err)) from None

    def actor_id(self, slot: int) -> str:
        """Stable id of the worker in `slot`."""
        prefix = self.id_prefix or _host_chunk()
        return f"{prefix}-{slot}"


def _host_chunk() -> str:
    name = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())
    return name or "actor"


@dataclass
class LearnerConfig(ServiceConfig, MethodSettings, SwitchSettings):
    """d2sr-learner: TD3 + HER from the replay, weights broadcast, epochs, switch + reset."""

    section: ClassVar[str] = "learner"

    env: EnvId = DEFAULT_ENV
    """Gymnasium-Robotics Fetch env id (for shapes and evaluation)."""
    device: str = "cpu"
    """Torch device of the networks: cpu, cuda, cuda:N or auto (a GPU if there is one)."""
    torch_threads: int | None = None
    """Torch CPU threads (default: OMP_NUM_THREADS, else a quarter of the cores, leaving the rest to actors and replay)."""
    seed: int = 0
    """Seed of the network initialisation and TD3 noise."""
    episodes_per_epoch: int = 50
    """Episodes inserted into the replay per epoch, after the prefill that fills it to its minimum size (owed no updates)."""
    eval_episodes: int = 10
    """Deterministic test episodes at each epoch end."""
    batch_size: int = 2048
    """Transitions per TD3 update."""
    hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """Widths of the actor and critic MLPs (ReLU)."""
    gamma: float = 0.98
    """Discount."""
    polyak: float = 0.95
    """Target update: target = polyak * target + (1 - polyak) * online."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    policy_delay: int = 2
    """Actor and target updates every `policy_delay` critic updates (TD3)."""
    target_noise: float = 0.2
    """Std of the target policy smoothing noise."""
    target_noise_clip: float = 0.5
    """Clip of the target policy smoothing noise."""
    action_l2: float = 1.0
    """Weight of the actor's action L2 penalty."""
    norm_eps: float = 0.01
    """Floor of the normaliser's std."""
    norm_clip: float = 5.0
    """Normalised inputs are clipped to [-clip, clip]."""
    weights_every: int = 20
    """Publish weights every this many updates (and at once after a reset)."""
    prefetch: int = 4
    """Sample requests kept in flight to hide transport time."""
    eval_timeout_s: float = 60.0
    """Longest wait for the actors' test episodes of one epoch."""
    out_dir: Path | None = None
    """Run directory for checkpoints, metrics.csv, TensorBoard (default: runs/<run>)."""
    resume: bool = False
    """Continue from the checkpoint in the run directory."""
    branch_from: Path | None = None
    """Start from this prefix run's checkpoint (its networks, normalisers, counters, RNG) instead of from scratch: a branch at the switch. --resume wins once this run has its own checkpoint."""

    def validate(self) -> None:
        super().validate()
        _check_env(self.env)
        self.validate_dense_reward()
        if self.branch_from is not None and not (Path(self.branch_from) / "checkpoint.pt").is_file():
            raise ConfigError(f"--branch-from {self.branch_from}: no checkpoint.pt there (not a finished prefix run)")
        self.validate_switch()
        _positive(self, "episodes_per_epoch", "batch_size", "policy_delay", "weights_every", "prefetch")
        _positive(self, "actor_lr", "critic_lr", "norm_eps", "norm_clip", "eval_timeout_s")
        _non_negative(self, "eval_episodes", "target_noise", "target_noise_clip", "action_l2")
        if not 0.0 < self.gamma < 1.0:
            raise ConfigError(f"gamma must be in (0, 1), got {self.gamma}")
        if not 0.0 <= self.polyak < 1.0:
            raise ConfigError(f"polyak must be in [0, 1), got {self.polyak}")
        if self.torch_threads is not None and self.torch_threads <= 0:
            raise ConfigError(f"torch_threads must be > 0, got {self.torch_threads}")
        if not self.hidden_sizes or min(self.hidden_sizes) <= 0:
            raise ConfigError(f"hidden_sizes must be positive widths, got {list(self.hidden_sizes)}")
        try:
            self.device = devices.resolve(self.device)
        except devices.DeviceError as err:
            raise ConfigError(str(err)) from None

    @property
    def run_dir(self) -> Path:
        return self.out_dir if self.out_dir is not None else Path("runs") / self.run


C = TypeVar("C", bound=ServiceConfig)


def read_file(path: Path) -> dict[str, Any]:
    """The mapping in a TOML (.toml) or YAML (.yaml/.yml) file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        if path.suffix == ".toml":
            data = tomllib.loads(path.read_text())
        elif path.suffix in (".yaml", ".yml"):
            data = yaml.safe_load(path.read_text()) or {}
        else:
            raise ConfigError(f"config file {path}: use .toml, .yaml or .yml")
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"config file {path}: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a table of settings at top level")
    return migrate(data, str(path))


def migrate(data: dict[str, Any], source: str) -> dict[str, Any]:
    """Settings written by an earlier d2sr, as today's (a run's config.yaml, so old runs resume).

    - `no_multicast` (a flag that read `--no-no-multicast` when a file set it) became
      `multicast`, its opposite, in every table.
    - The replay's `samples_per_insert` (sampled transitions per inserted transition) became
      `updates_per_episode`, the same rate counted in the learner's batches: updates_per_episode
      = samples_per_insert * episode_steps / batch_size. The train table, which had no rate,
      gets it too. ConfigError naming the setting where it cannot be worked out.
    - The replay's `batch_size` (its limiter counted sampled transitions) went: the limiter
      counts batches. An `error_buffer` given then was in transitions and becomes
      error_buffer / batch_size updates."""
    data = _renamed_multicast(data)
    replay = data.get("replay")
    if not isinstance(replay, dict) or not {"samples_per_insert", "batch_size"} & replay.keys():
        return data
    replay = dict(replay)
    learner = data.get("learner") if isinstance(data.get("learner"), dict) else {}
    train = data.get("train") if isinstance(data.get("train"), dict) else {}
    batch = replay.pop("batch_size", None) or learner.get("batch_size")
    migrated = {**data, "replay": replay}
    if isinstance(replay.get("error_buffer"), int | float) and isinstance(batch, int) and batch > 0:
        replay["error_buffer"] = replay["error_buffer"] / batch
    if "samples_per_insert" not in replay:
        return migrated
    old = replay.pop("samples_per_insert")
    env = replay.get("env") or learner.get("env") or train.get("env")
    if not isinstance(old, int | float) or not isinstance(batch, int) or env not in ENVS:
        raise ConfigError(
            f"{source}: replay.samples_per_insert={old!r} (an earlier version's setting) cannot be migrated to "
            "updates_per_episode: it needs a number, the learner's batch_size and the env"
        )
    rate = round(float(old) * env_spec(env).episode_steps / batch, 6)
    replay.setdefault("updates_per_episode", rate)
    if isinstance(data.get("train"), dict):
        migrated["train"] = {**train, "updates_per_episode": train.get("updates_per_episode", rate)}
    return migrated


def _renamed_multicast(data: dict[str, Any]) -> dict[str, Any]:
    def table(values: dict[str, Any]) -> dict[str, Any]:
        if "no_multicast" not in values:
            return values
        values = dict(values)
        values.setdefault("multicast", not values.pop("no_multicast"))
        return values

    return {k: table(v) if isinstance(v, dict) else v for k, v in table(data).items()}


def section_of(data: Mapping[str, Any], section: str, fields: set[str], source: str) -> dict[str, Any]:
    """The settings of `section` in file data: `common` plus the section's own table, or the
    whole mapping where the file has no tables. Unknown tables or keys raise ConfigError."""
    if not any(isinstance(v, dict) for k, v in data.items() if k not in RECORDS):
        return {k: v for k, v in data.items() if k not in RECORDS}
    unknown = [k for k in data if k not in SECTIONS + RECORDS]
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {unknown}; expected {list(SECTIONS)}")
    common = {k: v for k, v in (data.get("common") or {}).items() if k in fields}
    return {**common, **(data.get(section) or {})}


def apply(cfg: C, values: Mapping[str, Any], source: str) -> C:
    """`cfg` with `values` applied; unknown keys and ill-typed values raise ConfigError."""
    hints = get_type_hints(type(cfg))
    known = {f.name for f in dataclasses.fields(cfg)}
    changes: dict[str, Any] = {}
    for key, value in values.items():
        name = key.replace("-", "_")
        if name not in known:
            raise ConfigError(f"{source}: unknown {cfg.section} setting {key!r}; known: {', '.join(sorted(known))}")
        changes[name] = _convert(value, hints[name], f"{source}: {key}")
    return dataclasses.replace(cfg, **changes)


def _convert(value: Any, hint: Any, where: str) -> Any:
    """A file value as the field's type (lists to tuples, str to Path), or ConfigError."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_convert(v, args[0], where) for v in value)
    if hint is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a path string, got {value!r}")
        return Path(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported setting type {hint}")


def resolve(
    cls: type[C],
    *,
    profile: str = "paper",
    config_file: Path | None = None,
    section: str | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    base: Mapping[str, Mapping[str, Any]] | None = None,
) -> C:
    """Defaults, then the profile, then `base` (a named plan's tables: ServiceConfig.named_defaults),
    then the config file, then `overrides` (parse_overrides' tables), for one service config class."""
    section = section or cls.section
    cfg = cls(profile=profile)  # type: ignore[arg-type]
    cfg = apply(cfg, PROFILES[profile].get(section, {}), f"profile {profile!r}")
    if base and base.get(section):
        cfg = apply(cfg, base[section], "the named plan")
    if config_file is not None:
        fields = {f.name for f in dataclasses.fields(cls)}
        values = section_of(read_file(config_file), section, fields, str(config_file))
        values = {k: v for k, v in values.items() if k.replace("-", "_") not in ("profile", "config")}
        cfg = apply(cfg, values, str(config_file))
    if overrides and overrides.get(section):
        cfg = apply(cfg, overrides[section], "--set")
    return dataclasses.replace(cfg, config=config_file)


OVERRIDE_TABLES = ("train", "replay", "actor", "learner")
NOT_OVERRIDABLE = ("config", "profile", "overrides")
"""Settings a `--set` cannot give: the file and profile are read before the overrides, and an
override does not override overrides."""


def parse_overrides(
    items: Sequence[str], classes: Mapping[str, type], flag: str = "--set"
) -> dict[str, dict[str, Any]]:
    """`TABLE.KEY=VALUE` items as typed tables, each value read as its setting's type (a list
    as `[a, b]` or `a,b`; `null` for none). `classes`: each table's config class. ConfigError
    naming `flag` and the item for a malformed one, an unknown table or key, or a bad value."""
    tables: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        table, dot, name = key.strip().partition(".")
        name = name.replace("-", "_")
        if not sep or not dot or not table or not name:
            raise ConfigError(f"{flag} {item!r}: expected TABLE.KEY=VALUE, e.g. learner.batch_size=512")
        if table not in classes:
            raise ConfigError(f"{flag} {item!r}: unknown table {table!r}; expected one of {list(classes)}")
        hints = get_type_hints(classes[table])
        known = sorted(f.name for f in dataclasses.fields(classes[table]) if f.name not in NOT_OVERRIDABLE)
        if name not in known:
            raise ConfigError(f"{flag} {item!r}: unknown {table} setting {name!r}; known: {', '.join(known)}")
        if name in tables.get(table, {}):
            raise ConfigError(f"{flag} {item!r}: {table}.{name} is given twice")
        where = f"{flag} {table}.{name}"
        tables.setdefault(table, {})[name] = _convert(_from_text(text.strip(), hints[name], where), hints[name], where)
    return tables


def _from_text(text: str, hint: Any, where: str) -> Any:
    """A command-line value as the plain data a config file would hold for a setting of type `hint`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if text.lower() in ("null", "none", "~") and type(None) in args:
            return None
        return _from_text(text, next(a for a in args if a is not type(None)), where)
    if origin is tuple:
        inner = text[1:-1] if text.startswith("[") and text.endswith("]") else text
        return [_from_text(part.strip(), args[0], where) for part in inner.split(",") if part.strip()]
    if hint is bool:
        words = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}
        if text.lower() not in words:
            raise ConfigError(f"{where}: expected true or false, got {text!r}")
        return words[text.lower()]
    for number in (int, float):
        if hint is number:
            try:
                return number(text)
            except ValueError:
                kind = "an integer" if number is int else "a number"
                raise ConfigError(f"{where}: expected {kind}, got {text!r}") from None
    return text  # str, Path, a Literal's choices: _convert checks them


def parse_args(cls: type[C], argv: Sequence[str] | None = None, *, prog: str, description: str | None = None) -> C:
    """Parse a service's command line into its config: profile and config file first, then
    every flag over them. Exits with status 2 and a clear message on any bad setting, so
    nothing starts with a bad argument."""
    argv = list(sys.argv[1:] if argv is None else argv)
    description = description or cls.__doc__
    first = tyro.cli(cls, args=argv, prog=prog, description=description)
    try:
        named_profile, base = first.named_defaults()
        profile = named_profile if first.profile == "auto" and named_profile else first.profile
        if profile == "auto":  # the device the file and the flags give, not the default's
            given = resolve(
                cls, profile="paper", config_file=first.config, overrides=first.override_tables(), base=base
            )
            device = tyro.cli(cls, default=given, args=argv, prog=prog, description=description).profile_device()
            profile = auto_profile(device)
        defaults = resolve(cls, profile=profile, config_file=first.config, overrides=first.override_tables(), base=base)
        cfg = tyro.cli(cls, default=defaults, args=argv, prog=prog, description=description)
        cfg = dataclasses.replace(cfg, profile=profile)  # an explicit `--profile auto` too: the one it stands for
        cfg.validate()
    except ConfigError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    return cfg


def plain(value: Any) -> Any:
    """A setting's value as a config file holds it (paths as strings, tuples as lists)."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple | list):
        return [plain(v) for v in value]
    return value


T = TypeVar("T")


def parse_command(cls: type[T], argv: Sequence[str] | None = None, *, prog: str, description: str | None = None) -> T:
    """Parse a tool command's own options (no profile, settings file or run name: those are
    the services'), then its `validate()`; exit 2 with the message on a bad one, before
    anything starts."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = tyro.cli(cls, args=argv, prog=prog, description=description or cls.__doc__)
    try:
        cfg.validate()  # type: ignore[attr-defined]
    except ConfigError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    return cfg


def to_dict(cfg: ServiceConfig) -> dict[str, Any]:
    """Plain data (for the resolved config file of a run)."""
    return {f.name: plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


__all__ = [
    "PROFILES",
    "ActorConfig",
    "MethodSettings",
    "RateSettings",
    "StreamSettings",
    "SwitchSettings",
    "ConfigError",
    "LearnerConfig",
    "ReplayConfig",
    "ServiceConfig",
    "TransportSettings",
    "apply",
    "parse_args",
    "parse_command",
    "parse_overrides",
    "read_file",
    "resolve",
    "to_dict",
]
