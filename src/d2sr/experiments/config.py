"""`d2sr experiment`'s settings: the comparison, its seeds and root, how its runs are launched;
every other `d2sr train` setting passes through to each run."""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from d2sr.core import devices
from d2sr.core.config import (
    ConfigError,
    DenseReward,
    Flat,
    LearnerConfig,
    MethodName,
    MethodSettings,
    Profile,
    ServiceConfig,
    SwitchSettings,
    settings,
    to_dict,
)
from d2sr.core.trigger import SwitchTrigger
from d2sr.experiments.tables import EXPERIMENTS, ExperimentName
from d2sr.training.config import TrainConfig, service_configs

Launcher = Literal["local", "slurm", "submitit-local"]

PLANNED_PER_RUN = ("run", "method", "dense_reward", "noise", "switch_trigger", "resets")
"""`d2sr train` settings the plan gives each run: refused as the experiment's own."""
PLANNED = (*PLANNED_PER_RUN, "seed", "epochs", "switch_epoch")
"""Settings the plan is made from: not for --sweep (a prefix is as long as the switch epoch)."""
_TRAIN_DEFAULTS = to_dict(TrainConfig())
_GIVEN_BY_THE_PLAN = "Refused: the plan gives each run its own (see --dry-run)."


def split_values(text: str) -> list[str]:
    """`a,b,[c,d]` as ['a', 'b', '[c,d]']: commas inside brackets belong to a list value."""
    values, depth, current = [], 0, ""
    for char in text:
        depth += {"[": 1, "]": -1}.get(char, 0)
        if char == "," and depth == 0:
            values.append(current.strip())
            current = ""
        else:
            current += char
    values.append(current.strip())
    return [v for v in values if v]


# d2sr train's settings that the experiment gives its runs itself: still flags, so that one given
# is refused by name (validate), and --help says so instead of offering them. tyro takes a help
# of its own on a field of the class that declares it, so the groups holding four of them are
# subclassed for it (their defaults d2sr train's).
@dataclass
class PlannedRewards(MethodSettings):
    """The run's method and dense reward: each run's own, from the plan."""

    method: Annotated[MethodName, tyro.conf.arg(help=_GIVEN_BY_THE_PLAN)] = MethodSettings.method
    dense_reward: Annotated[DenseReward, tyro.conf.arg(help=_GIVEN_BY_THE_PLAN)] = MethodSettings.dense_reward


@dataclass
class PlannedSwitch(SwitchSettings):
    """d2sr train's switch settings; the trigger and the resets are each run's own, from the plan."""

    switch_trigger: Annotated[SwitchTrigger, tyro.conf.arg(help=_GIVEN_BY_THE_PLAN)] = SwitchSettings.switch_trigger
    resets: Annotated[int, tyro.conf.arg(help=_GIVEN_BY_THE_PLAN)] = SwitchSettings.resets


@dataclass
class ExperimentConfig(TrainConfig):
    """Run one of the paper's comparisons over seeds, then its figure and report.md.

    baselines (Fig. 2): Dense, Sparse, D2S, D2SR. ablation (Fig. 3): D2S, D2S + Sparse Reward,
    D2S + Reset Net, D2SR. dense-rewards (Fig. 4): D2SR with r1..r4, and Sparse. noise (Fig. 5,
    r2): Dense, D2S, D2SR with noise 0.01 on states and rewards, and Dense without noise.
    adaptive (beyond the paper): D2SR at the fixed epoch, D2SR switching when the dense phase
    plateaus, the same with up to 3 resets, Sparse, D2SR switching on the replay's sample-quality
    counts and D2SR warming up after the reset (these two on 3 seeds).
    Runs land in <root>/<variant>-s<seed> (root: runs/<experiment>); switching methods branch
    from one dense prefix per seed. Finished runs are kept and stopped ones resumed: run the
    same command again after a stop. The experiment sets method, dense reward, noise and seed.

    Examples:
      d2sr experiment baselines --dry-run
      d2sr experiment baselines --seeds 2 --epochs 60 --switch-epoch 20 --parallel 2
      d2sr experiment baselines --seeds 2 --epochs 60 --switch-epoch 20 --status
      d2sr experiment noise --launcher slurm --slurm-partition gpu --slurm-gpus 1 --device cuda
    """

    experiment: tyro.conf.Positional[ExperimentName] = "baselines"
    """Which comparison."""
    # d2sr train's settings that the experiment gives its runs itself (four more in PlannedRewards
    # and PlannedSwitch): refused by name where given (validate), and --help says so.
    run: Annotated[str, tyro.conf.arg(help="Refused: each run is <variant>-s<seed> under --root.")] = "default"
    noise: Annotated[float, tyro.conf.arg(help=_GIVEN_BY_THE_PLAN)] = 0.0
    switch: Annotated[PlannedSwitch, Flat] = field(default_factory=PlannedSwitch)
    rewards: Annotated[PlannedRewards, Flat] = field(default_factory=PlannedRewards)
    resume: Annotated[Path | None, tyro.conf.arg(help="Refused: run the same command again to resume.")] = None
    branch_from: Annotated[
        Path | None, tyro.conf.arg(help="Refused: switching runs branch from their seed's prefix (see --branch).")
    ] = None
    seeds: int = 5
    """Seeds per variant: --seed, --seed + 1, ... (the paper: 5)."""
    root: Path | None = None
    """Folder of the experiment's runs (default: <runs-dir>/<experiment>)."""
    dry_run: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Print the plan, one line per run, and start nothing."""
    status: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Print each planned run's state, progress and ETA, read from its run directory (no Zenoh), and start nothing."""
    branch: bool = True
    """Branch the switching methods from one dense prefix per seed; --no-branch trains every run from scratch, as the paper did."""
    parallel: int = 1
    """Runs at the same time on this machine (each its own hub port, logs and torch threads)."""
    retries: int = 2
    """Times a run whose `d2sr train` failed (any exit status but 0 and 2, the latter a refusal) is resumed, in this command."""
    launcher: Launcher = "local"
    """local: processes here; slurm: one Slurm job per run through submitit, branches held by a dependency on their prefix's job, and return; submitit-local: the same jobs, run here."""
    slurm_partition: str | None = None
    """Slurm partition of the jobs."""
    slurm_time_min: int = 24 * 60
    """Slurm time limit of one run, in minutes."""
    slurm_cpus: int = 8
    """CPU cores per job (the services are local processes on the job's node)."""
    slurm_gpus: int = 0
    """GPUs per job (use with --device cuda)."""
    slurm_mem_gb: int = 16
    """Memory per job."""
    evaluate_episodes: int = 0
    """After each run finishes (prefixes aside), `d2sr evaluate RUN --episodes N --ship`: evaluation.json and policy.pt (0: none)."""
    devices: tuple[str, ...] = ()
    """Spread the runs' learners over these devices, round robin in launch order (cuda:0 cuda:1, or cuda:0,cuda:1); default: --device for all."""
    variants: tuple[str, ...] = ()
    """Only these variants' runs (and the prefixes they branch from), e.g. --variants d2sr-samples d2sr-warmup; default: all."""
    sweep: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="TABLE.KEY=V1,V2")] = ()
    """Cross the plan with a grid, one --sweep per setting, e.g. --sweep learner.polyak=0.95,0.99 --sweep learner.batch_size=256,512; run names carry the values."""

    def profile_device(self) -> str:
        """--devices' first where they spread the runs (each run trains on one of them, so they must
        share a profile: ConfigError for cpu beside cuda), else --device."""
        spread = [d for item in self.devices for d in split_values(item)]
        try:
            kinds = {devices.is_cuda(devices.check_name(d)) for d in spread if d != "auto"}
        except devices.DeviceError as err:
            raise ConfigError(f"--devices: {err}") from None
        if len(kinds) > 1:
            raise ConfigError(
                f"--devices {' '.join(spread)}: CPU and CUDA learners want different profiles; give --profile"
            )
        return spread[0] if spread else self.device

    def named_defaults(self) -> tuple[Profile | None, dict[str, dict[str, Any]]]:
        """The named plan's protocol (plans.Protocol), under the --config file, --set and the flags."""
        protocol = EXPERIMENTS[self.experiment].protocol
        return protocol.profile, self.parse(*protocol.settings, flag=f"the {self.experiment} plan")

    def sweep_axes(self) -> list[list[str]]:
        """Each --sweep as its `TABLE.KEY=VALUE` settings, in order. ConfigError naming a bad one."""
        axes: list[list[str]] = []
        swept: set[str] = set()
        given = {item.partition("=")[0].strip() for item in self.overrides}
        for item in self.sweep:
            key, sep, text = (part.strip() for part in item.partition("="))
            values = split_values(text)
            if not sep or not values:
                raise ConfigError(f"--sweep {item!r}: expected TABLE.KEY=V1,V2,..., e.g. learner.polyak=0.95,0.99")
            if key in swept or key in given:
                raise ConfigError(f"--sweep {item!r}: {key} is " + ("swept twice" if key in swept else "also --set"))
            table, _, name = key.partition(".")
            if table == "train" and name.replace("-", "_") in PLANNED:
                raise ConfigError(f"--sweep {item!r}: the plan itself sets {name} (its variants, seeds and switch)")
            settings = [f"{key}={value}" for value in values]
            typed = [next(iter(t.values())) for s in settings for t in self.parse(s, flag="--sweep").values()]
            if len({repr(v) for v in typed}) < len(typed):
                raise ConfigError(f"--sweep {item!r}: a value is given twice")
            swept.add(key)
            axes.append(settings)
        return axes

    def grid(self) -> list[tuple[str, ...]]:
        """Every combination of the swept values (one empty point without --sweep)."""
        return list(itertools.product(*self.sweep_axes()))

    @property
    def devices_elsewhere(self) -> bool:
        """Whether the learners' devices are not this machine's to check: the runs go to Slurm
        nodes (each `d2sr train` there refuses a missing one, failing its job), or the command
        only plans (--dry-run) or reads (--status), as on a login node."""
        return self.launcher == "slurm" or self.dry_run or self.status

    def check_device(self, name: str) -> str:
        """Checked on this machine, unless its learners run elsewhere (then: its syntax only)."""
        return devices.check_name(name) if self.devices_elsewhere else devices.resolve(name)

    def check_service(self, service: ServiceConfig) -> None:
        """As d2sr train, but a learner's device is checked where it runs (devices_elsewhere)."""
        if self.devices_elsewhere and isinstance(service, LearnerConfig):
            devices.check_name(service.device)
            service = dataclasses.replace(service, device="cpu")
        service.validate()

    def validate(self) -> None:
        if self.resume is not None or self.branch_from is not None:
            raise ConfigError(
                "an experiment resumes and branches its runs itself: --resume and --branch-from are d2sr train's"
            )
        given = settings(type(self))
        for name in PLANNED_PER_RUN:  # from a flag, the --config file or --set: each would be lost
            if (value := given[name].get(self)) != _TRAIN_DEFAULTS[name]:
                flag = f"--{name.replace('_', '-')} {value}"
                what = "names each run (place them with --root)" if name == "run" else f"gives each run its {name}"
                raise ConfigError(f"{flag}: the experiment {what} from its plan (see --dry-run); leave it out")
        super().validate()  # the services without a sweep
        for point in self.grid() if self.sweep else ():  # and at every grid point of one
            service_configs(self, resuming=False, sweep_point=point)
        labels = [v.label for v in EXPERIMENTS[self.experiment].variants]
        unknown = [v for v in self.variants if v not in labels]
        if unknown:
            raise ConfigError(f"--variants {' '.join(unknown)}: {self.experiment} has {', '.join(labels)}")
        if self.dry_run and self.status:
            raise ConfigError("--dry-run and --status: give one of them")
        if self.seeds <= 0:
            raise ConfigError(f"seeds must be > 0, got {self.seeds}")
        if self.parallel <= 0:
            raise ConfigError(f"parallel must be > 0, got {self.parallel}")
        if self.retries < 0:
            raise ConfigError(f"retries must be >= 0, got {self.retries}")
        if self.evaluate_episodes < 0:
            raise ConfigError(f"evaluate_episodes must be >= 0, got {self.evaluate_episodes}")
        if self.devices and self.launcher == "slurm":
            raise ConfigError("--devices spreads runs over this machine's GPUs; a Slurm job has its own (--slurm-gpus)")
        try:  # `cuda:0 cuda:1` or `cuda:0,cuda:1`
            self.devices = tuple(self.check_device(d) for item in self.devices for d in split_values(item))
        except devices.DeviceError as err:
            raise ConfigError(f"--devices: {err}") from None
        if self.slurm_time_min <= 0 or self.slurm_cpus <= 0 or self.slurm_gpus < 0 or self.slurm_mem_gb <= 0:
            raise ConfigError("slurm time, cpus and memory must be > 0 and gpus >= 0")
        if self.branch and not 0 < self.switch.switch_epoch < self.switch.epochs:
            raise ConfigError(
                f"branching needs 0 < switch_epoch < epochs (got {self.switch.switch_epoch} and {self.switch.epochs}); "
                "or give --no-branch"
            )

    @property
    def experiment_dir(self) -> Path:
        return Path(self.root) if self.root is not None else self.runs_dir / self.experiment
