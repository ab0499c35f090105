"""`d2sr experiment`'s settings: the comparison, its seeds and root, how its runs are launched;
every other `d2sr train` setting passes through to each run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from d2sr.cli.experiment.plans import ExperimentName
from d2sr.cli.train import TrainConfig
from d2sr.core import devices
from d2sr.core.config import ConfigError

Launcher = Literal["local", "slurm", "submitit-local"]


@dataclass
class ExperimentConfig(TrainConfig):
    """Run one of the paper's comparisons over seeds, then its figure and report.md.

    baselines (Fig. 2): Dense, Sparse, D2S, D2SR. ablation (Fig. 3): D2S, D2S + Sparse Reward,
    D2S + Reset Net, D2SR. dense-rewards (Fig. 4): D2SR with r1..r4, and Sparse. noise (Fig. 5,
    r2): Dense, D2S, D2SR with noise 0.01 on states and rewards, and Dense without noise.
    adaptive (beyond the paper): D2SR at the fixed epoch, D2SR switching when the dense phase
    plateaus, the same with up to 3 resets, and Sparse.
    Runs land in <root>/<variant>-s<seed> (root: runs/<experiment>); switching methods branch
    from one dense prefix per seed. Finished runs are kept and stopped ones resumed: run the
    same command again after a stop. The experiment sets method, dense reward, noise and seed.

    Examples:
      d2sr experiment baselines --dry-run
      d2sr experiment baselines --seeds 2 --epochs 60 --switch-epoch 20 --parallel 2
      d2sr experiment baselines --seeds 2 --epochs 60 --switch-epoch 20 --status
      d2sr experiment noise --launcher slurm --slurm-partition gpu --slurm-gpus 1 --device cuda
    """

    experiment: ExperimentName = "baselines"
    """Which comparison."""
    seeds: int = 5
    """Seeds per variant: --seed, --seed + 1, ... (the paper: 5)."""
    root: Path | None = None
    """Folder of the experiment's runs (default: <runs-dir>/<experiment>)."""
    dry_run: bool = False
    """Print the plan, one line per run, and start nothing."""
    status: bool = False
    """Print each planned run's state, progress and ETA, read from its run directory (no Zenoh), and start nothing."""
    no_branch: bool = False
    """Train every run from scratch, as the paper did, instead of branching at the switch."""
    parallel: int = 1
    """Runs at the same time on this machine (each its own hub port, logs and torch threads)."""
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
    """Spread the runs' learners over these devices, round robin in launch order (e.g. cuda:0 cuda:1); default: --device for all."""

    def check_device(self, name: str) -> str:
        """Checked on this machine, unless the runs go to Slurm nodes (there: its syntax only)."""
        return devices.check_name(name) if self.launcher == "slurm" else devices.resolve(name)

    def validate(self) -> None:
        if self.resume is not None or self.branch_from is not None:
            raise ConfigError(
                "an experiment resumes and branches its runs itself: --resume and --branch-from are d2sr train's"
            )
        super().validate()
        if self.dry_run and self.status:
            raise ConfigError("--dry-run and --status: give one of them")
        if self.seeds <= 0:
            raise ConfigError(f"seeds must be > 0, got {self.seeds}")
        if self.parallel <= 0:
            raise ConfigError(f"parallel must be > 0, got {self.parallel}")
        if self.evaluate_episodes < 0:
            raise ConfigError(f"evaluate_episodes must be >= 0, got {self.evaluate_episodes}")
        if self.devices and self.launcher == "slurm":
            raise ConfigError("--devices spreads runs over this machine's GPUs; a Slurm job has its own (--slurm-gpus)")
        try:
            self.devices = tuple(self.check_device(d) for d in self.devices)
        except devices.DeviceError as err:
            raise ConfigError(f"--devices: {err}") from None
        if self.slurm_time_min <= 0 or self.slurm_cpus <= 0 or self.slurm_gpus < 0 or self.slurm_mem_gb <= 0:
            raise ConfigError("slurm time, cpus and memory must be > 0 and gpus >= 0")
        if not self.no_branch and not 0 < self.switch_epoch < self.epochs:
            raise ConfigError(
                f"branching needs 0 < switch_epoch < epochs (got {self.switch_epoch} and {self.epochs}); "
                "or give --no-branch"
            )

    @property
    def experiment_dir(self) -> Path:
        return Path(self.root) if self.root is not None else self.runs_dir / self.experiment
