"""The schema: one typed config per service, with the paper's defaults (docs/design.md §4) and
a `cpu` profile, and the settings groups more than one of them needs, each defined once.

A service config holds its groups as fields (`LearnerConfig.switch: SwitchSettings`); a file,
`--set` and the flags name every setting flat all the same (`epochs`, `--epochs`): `settings`
is that flat view of a config class, `with_settings` sets flat settings in their groups.
"""

from __future__ import annotations

import dataclasses
import functools
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Self, TypeVar, get_type_hints

import tyro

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

    @classmethod
    def flat(cls, **values: Any) -> Self:
        """The defaults with settings given flat, as a file names them, each in the group that
        holds it: `LearnerConfig.flat(env="FetchReach-v4", switch_epoch=3)`."""
        return with_settings(cls(), values)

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

    def validate_switch(self, env: str | None) -> None:
        """Raise ConfigError naming the first bad setting; `env`: the run's (a samples trigger
        counting moved objects needs an env with an object)."""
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


G = TypeVar("G")

Flat = tyro.conf.OmitArgPrefixes
"""A nested group's flags are its fields' own names (`--epochs`, not `--switch.epochs`)."""


def group_of(cfg: object, group: type[G]) -> G:
    """A copy of the settings group `group` that `cfg` holds, to hand on to a service: a `group`
    itself where `cfg` holds a subclass of it (`d2sr experiment`'s, whose fields have help of
    their own). TypeError where it holds none."""
    held = (getattr(cfg, f.name) for f in dataclasses.fields(cfg))  # type: ignore[arg-type]
    own = next((value for value in held if isinstance(value, group)), None)
    if own is None:
        raise TypeError(f"{type(cfg).__name__} holds no {group.__name__}")
    return group(**{f.name: getattr(own, f.name) for f in dataclasses.fields(group)})  # type: ignore[arg-type]


@dataclass(frozen=True)
class Setting:
    """One setting as a file, `--set` and the flags name it: flat, wherever the config holds it."""

    name: str
    hint: Any
    """Its type."""
    group: str | None = None
    """The config's field of the nested group that holds it; None: a field of the config's own."""

    def get(self, cfg: object) -> Any:
        return getattr(getattr(cfg, self.group) if self.group else cfg, self.name)


@functools.cache
def settings(cls: type) -> dict[str, Setting]:
    """Every setting of config class `cls` by its flat name, nested groups' fields in their place."""
    hints = get_type_hints(cls)
    flat: dict[str, Setting] = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            inner = get_type_hints(hint)
            flat.update({g.name: Setting(g.name, inner[g.name], f.name) for g in dataclasses.fields(hint)})
        else:
            flat[f.name] = Setting(f.name, hint)
    return flat


C = TypeVar("C")


def with_settings(cfg: C, values: Mapping[str, Any]) -> C:
    """`cfg` with flat settings (`settings` names) replaced, each in the group that holds it."""
    known = settings(type(cfg))
    own: dict[str, Any] = {}
    grouped: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        if name not in known:
            raise TypeError(f"{type(cfg).__name__} has no setting {name!r}")
        group = known[name].group
        if group is None:
            own[name] = value
        else:
            grouped.setdefault(group, {})[name] = value
    for group, changes in grouped.items():
        own[group] = dataclasses.replace(getattr(cfg, group), **changes)
    return dataclasses.replace(cfg, **own)  # type: ignore[type-var]


@dataclass
class ReplayConfig(ServiceConfig):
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
    rewards: Annotated[MethodSettings, Flat] = field(default_factory=MethodSettings)
    """The run's method and dense reward: the rewards the replay computes on read."""
    rate: Annotated[RateSettings, Flat] = field(default_factory=RateSettings)
    """The rate its limiter holds the learner to."""
    streams: Annotated[StreamSettings, Flat] = field(default_factory=StreamSettings)
    """The sampler's random streams."""

    def validate(self) -> None:
        super().validate()
        _check_env(self.env)
        self.rewards.validate_dense_reward()
        _positive(self, "capacity", "max_batch_size", "max_payload_bytes")
        self.rate.validate_rate()
        self.streams.validate_streams()
        _non_negative(self, "her_k", "reward_noise", "min_size_to_sample")
        for path in self.load:
            if not Path(path).is_file():
                raise ConfigError(f"--load: no such MCAP file: {path}")
        try:
            check_chunk(self.id, "replay id")
        except KeyNameError as err:
            raise ConfigError(str(err)) from None


@dataclass
class ActorConfig(ServiceConfig):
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
    streams: Annotated[StreamSettings, Flat] = field(default_factory=StreamSettings)
    """The workers' random streams."""

    def validate(self) -> None:
        super().validate()
        _check_env(self.env)
        _positive(self, "n", "max_restart_backoff_s")
        self.streams.validate_streams()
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
class LearnerConfig(ServiceConfig):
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
    switch: Annotated[SwitchSettings, Flat] = field(default_factory=SwitchSettings)
    """How long it trains, when it switches and resets, how it clips TD targets."""
    rewards: Annotated[MethodSettings, Flat] = field(default_factory=MethodSettings)
    """The run's method and dense reward: when the method switches and resets."""

    def validate(self) -> None:
        super().validate()
        _check_env(self.env)
        self.rewards.validate_dense_reward()
        if self.branch_from is not None and not (Path(self.branch_from) / "checkpoint.pt").is_file():
            raise ConfigError(f"--branch-from {self.branch_from}: no checkpoint.pt there (not a finished prefix run)")
        self.switch.validate_switch(self.env)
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
