"""`d2sr experiment`: the paper's comparisons (section VI), one run directory per (variant,
seed), resumable, branched at the switch, run N at a time here or as Slurm jobs, then the
paper-style figure and report.

Branching: Dense, D2S, D2S + recompute, D2S + Reset and D2SR are the same run until the switch
epoch. Per seed (and dense reward and noise), that prefix trains once (`prefix-...-s<seed>`,
method dense, `switch_epoch` epochs); every such variant then continues from its checkpoint
and episode log (`d2sr train --branch-from`), so all start from the identical buffer,
networks, normaliser and RNG state. Sparse shares no prefix and trains from scratch.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from d2sr.cli.args import positional
from d2sr.cli.plot import read_run_curve
from d2sr.cli.report import report
from d2sr.cli.train import CONFIG_FILE, TrainConfig, learner_threads, service_configs
from d2sr.core.config import ConfigError, parse_args, read_file, resolve, to_dict
from d2sr.core.logs import setup_logging
from d2sr.core.methods import DENSE, method
from d2sr.core.run_dir import EVALUATION_FILE, read_config
from d2sr.core.shutdown import child_env, stop_on_signals

log = logging.getLogger("d2sr.experiment")

ExperimentName = Literal["baselines", "ablation", "dense-rewards", "noise", "adaptive", "push-120"]
Launcher = Literal["local", "slurm", "submitit-local"]
PAPER_NOISE = 0.01
PLAN_DIR = ".plan"
"""Under the experiment folder: each run's resolved settings (<run>.yaml) and console output (<run>.out)."""


@dataclass(frozen=True)
class Variant:
    label: str
    """Run directories are <label>-s<seed>; the figure groups by it."""
    method: str
    dense_reward: str = "r3"
    noise: float = 0.0
    switch_trigger: str = "epoch"
    resets: int = 1
    seeds: int | None = None
    """At most this many seeds, the first ones (None: every seed of the experiment)."""


@dataclass(frozen=True)
class Experiment:
    figure: str
    """The paper's figure it reproduces."""
    variants: tuple[Variant, ...]
    by_seed: bool = False
    """Plan seed after seed (its prefix, then its runs in variant order) instead of every prefix
    first: each seed's runs are done, and its prefix's large files needed, within a few hours."""
    prefix_alone: bool = False
    """A prefix even where one variant alone would branch from it: two shorter runs survive a
    stop better than one long one, and the prefix can serve variants added later."""


EXPERIMENTS: dict[str, Experiment] = {
    "baselines": Experiment("Fig. 2", (Variant("dense", "dense"), Variant("sparse", "sparse"), Variant("d2s", "d2s"), Variant("d2sr", "d2sr"))),
    "ablation": Experiment("Fig. 3", (Variant("d2s", "d2s"), Variant("d2s-recompute", "d2s-recompute"), Variant("d2s-reset", "d2s-reset"), Variant("d2sr", "d2sr"))),
    "dense-rewards": Experiment("Fig. 4", (*(Variant(f"d2sr-{r}", "d2sr", dense_reward=r) for r in ("r1", "r2", "r3", "r4")), Variant("sparse", "sparse"))),
    # R_d^2, the paper's pick of the dense rewards; noise on states and rewards, and Dense without it.
    "noise": Experiment("Fig. 5", (
        Variant("dense", "dense", "r2", PAPER_NOISE), Variant("d2s", "d2s", "r2", PAPER_NOISE),
        Variant("d2sr", "d2sr", "r2", PAPER_NOISE), Variant("no-noise", "dense", "r2", 0.0),
    )),
    # Beyond the paper: switch when the dense phase plateaus, and reset again when the sparse one does.
    "adaptive": Experiment("beyond the paper", (
        Variant("d2sr", "d2sr"), Variant("d2sr-plateau", "d2sr", switch_trigger="plateau"),
        Variant("d2sr-plateau-resets", "d2sr", switch_trigger="plateau", resets=3), Variant("sparse", "sparse"),
    )),
    # The comparison that decides (docs/results.md, push-120): D2SR and Sparse on every seed,
    # Dense and D2S on the first three, seed after seed.
    "push-120": Experiment("Fig. 2 at the authors' single-process update rate", (
        Variant("d2sr", "d2sr"), Variant("sparse", "sparse"), Variant("dense", "dense", seeds=3),
        Variant("d2s", "d2s", seeds=3),
    ), by_seed=True, prefix_alone=True),
}  # fmt: skip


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
    no_branch: bool = False
    """Train every run from scratch, as the paper did, instead of branching at the switch."""
    parallel: int = 1
    """Runs at the same time on this machine (each its own hub port, logs and torch threads)."""
    launcher: Launcher = "local"
    """local: processes here; slurm: one Slurm job per run through submitit; submitit-local: the same path, run here."""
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

    def validate(self) -> None:
        if self.resume is not None or self.branch_from is not None:
            raise ConfigError(
                "an experiment resumes and branches its runs itself: --resume and --branch-from are d2sr train's"
            )
        super().validate()
        if self.seeds <= 0:
            raise ConfigError(f"seeds must be > 0, got {self.seeds}")
        if self.parallel <= 0:
            raise ConfigError(f"parallel must be > 0, got {self.parallel}")
        if self.evaluate_episodes < 0:
            raise ConfigError(f"evaluate_episodes must be >= 0, got {self.evaluate_episodes}")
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


@dataclass(frozen=True)
class PlannedRun:
    name: str
    method: str
    dense_reward: str
    noise: float
    seed: int
    epochs: int
    branch_from: str | None = None
    """Name of the prefix run (in the same folder) this run continues."""
    switch_trigger: str = "epoch"
    resets: int = 1

    def line(self, root: Path) -> str:
        text = (
            f"run={root / self.name} method={self.method} dense_reward={self.dense_reward} noise={self.noise:g} "
            f"seed={self.seed} epochs={self.epochs}"
        )
        if (self.switch_trigger, self.resets) != ("epoch", 1):
            text += f" switch_trigger={self.switch_trigger} resets={self.resets}"
        return text + (f" branch_from={root / self.branch_from}" if self.branch_from else "")


def plan(cfg: ExperimentConfig) -> list[PlannedRun]:
    """Every run of the experiment, prefixes first (or seed after seed, `Experiment.by_seed`);
    a prefix only where two or more variants share it (one, with `prefix_alone`): the same
    dense phase up to a fixed switch epoch (a plateau trigger's switch epoch is not known in
    advance)."""
    experiment = EXPERIMENTS[cfg.experiment]
    prefixes: list[PlannedRun] = []
    runs: list[PlannedRun] = []
    by_seed: list[PlannedRun] = []
    for index, seed in enumerate(range(cfg.seed, cfg.seed + cfg.seeds)):
        variants = [v for v in experiment.variants if v.seeds is None or index < v.seeds]
        seed_prefixes, seed_runs = len(prefixes), len(runs)
        shared: dict[tuple[str, float], list[Variant]] = {}
        for v in variants:
            if method(v.method).initial_phase == DENSE and v.switch_trigger == "epoch":
                shared.setdefault((v.dense_reward, v.noise), []).append(v)
        fewest = 1 if experiment.prefix_alone else 2
        branched = {key: members for key, members in shared.items() if len(members) >= fewest and not cfg.no_branch}
        names = {key: _prefix_name(key, seed, several=len(branched) > 1) for key in branched}
        for key, name in names.items():
            prefixes.append(PlannedRun(name, "dense", key[0], key[1], seed, cfg.switch_epoch))
        for v in variants:
            shares = method(v.method).initial_phase == DENSE and v.switch_trigger == "epoch"
            prefix = names.get((v.dense_reward, v.noise)) if shares else None
            runs.append(
                PlannedRun(
                    f"{v.label}-s{seed}", v.method, v.dense_reward, v.noise, seed, cfg.epochs, prefix,
                    v.switch_trigger, v.resets,
                )
            )  # fmt: skip
        by_seed += prefixes[seed_prefixes:] + runs[seed_runs:]
    return by_seed if experiment.by_seed else prefixes + runs


def _prefix_name(key: tuple[str, float], seed: int, *, several: bool) -> str:
    dense_reward, noise = key
    detail = f"-{dense_reward}{f'-noise{noise:g}' if noise else ''}" if several else ""
    return f"prefix{detail}-s{seed}"


def finished(run_dir: Path, epochs: int) -> bool:
    """Whether the run (joined to its prefix) has trained `epochs` epochs."""
    try:
        return int(read_run_curve(run_dir).epoch[-1]) >= epochs
    except (OSError, ValueError, IndexError):
        return False


# --- one run as a `d2sr train` command ------------------------------------------------------

EXPERIMENT_ONLY = {f.name for f in dataclasses.fields(ExperimentConfig)} - {
    f.name for f in dataclasses.fields(TrainConfig)
}
"""Settings of the experiment itself, not of its runs."""
NOT_IN_FILE = {"config", "profile", "resume", "hub", "branch_from", "run", "runs_dir"}


def planned_settings(cfg: ExperimentConfig, run: PlannedRun, threads: int | None = None) -> dict[str, Any]:
    """The run's settings file: the user's --config tables with this run's `train` table."""
    data: dict[str, Any] = read_file(cfg.config) if cfg.config is not None else {}
    if data and not any(isinstance(v, dict) for v in data.values()):
        data = {"train": data}  # a flat file holds train settings
    own = {k: v for k, v in to_dict(cfg).items() if k not in EXPERIMENT_ONLY | NOT_IN_FILE}
    own.update(method=run.method, dense_reward=run.dense_reward, noise=run.noise, seed=run.seed, epochs=run.epochs)
    own.update(switch_trigger=run.switch_trigger, resets=run.resets)
    own["torch_threads"] = cfg.torch_threads or threads
    data["train"] = {**(data.get("train") or {}), **own}
    return data


def train_argv(cfg: ExperimentConfig, run: PlannedRun, threads: int | None) -> list[str]:
    """The `d2sr train` arguments of one run: its settings in a YAML file beside the runs, so
    nothing is lost in quoting."""
    root = cfg.experiment_dir
    plan_dir = root / PLAN_DIR
    plan_dir.mkdir(parents=True, exist_ok=True)
    plan_file = plan_dir / f"{run.name}.yaml"
    plan_file.write_text(yaml.safe_dump(planned_settings(cfg, run, threads), sort_keys=False))
    argv = ["--config", str(plan_file), "--profile", cfg.profile, "--run", run.name, "--runs-dir", str(root)]
    if (root / run.name / CONFIG_FILE).is_file():
        argv += ["--resume", str(root / run.name)]  # a resumed branch keeps its own prefix
    elif run.branch_from:
        argv += ["--branch-from", str(root / run.branch_from)]
    return argv


REUSE_IGNORES = NOT_IN_FILE - {"profile"} | {
    "epochs", "torch_threads", "device", "log_level", "actors", "zenoh_config", "mode", "connect", "listen",
    "no_multicast",
}  # fmt: skip
"""Settings a kept or resumed run may differ in from the plan: where, how long and on what it
runs, not what it computes (a branch computes what its prefix would have)."""
_TRAIN_DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}


def resolved_settings(cfg: ExperimentConfig, run: PlannedRun) -> dict[str, dict[str, Any]]:
    """The run's tables as `d2sr train` will resolve them (the command's settings over the
    --config file's, over the profile's). ConfigError, naming the file, for a setting no
    service has: found here, before any run starts, not when that run does."""
    with tempfile.TemporaryDirectory() as tmp:
        plan_file = Path(tmp) / f"{run.name}.yaml"
        plan_file.write_text(yaml.safe_dump(planned_settings(cfg, run)))
        try:
            train = dataclasses.replace(
                resolve(TrainConfig, profile=cfg.profile, config_file=plan_file),
                run=run.name,
                runs_dir=cfg.experiment_dir,
            )
            services = service_configs(train, resuming=False)
        except ConfigError as err:
            raise ConfigError(str(err).replace(str(plan_file), f"--config {cfg.config}")) from None
    return {
        "train": to_dict(train),
        **{name: to_dict(getattr(services, name)) for name in ("replay", "learner", "actor")},
    }


def reuse_conflicts(cfg: ExperimentConfig, run: PlannedRun, resolved: dict[str, dict[str, Any]]) -> list[str]:
    """How an existing run directory of this name differs from the run the experiment plans
    ('table.setting: has X, planned Y'; none for a new run). Finished runs are kept and stopped
    ones resumed by name, so a run made with other settings (another experiment's, an older
    protocol's) would otherwise slip into the comparison unnoticed.

    Compared: every `train` setting but REUSE_IGNORES, and each service setting the --config
    file sets, as `d2sr train` resolves it (`resolved`: the run's resolved_settings)."""
    run_dir = cfg.experiment_dir / run.name
    if not (run_dir / CONFIG_FILE).is_file():
        return []
    stored = read_config(run_dir)
    conflicts = []
    for table, settings in planned_settings(cfg, run).items():
        if table == "train":
            wanted = {k: v for k, v in resolved["train"].items() if k not in REUSE_IGNORES}
            have = {**_TRAIN_DEFAULTS, **(stored.get("train") or {})}  # a setting added later ran at its default
        elif table in resolved and isinstance(settings, dict):
            wanted = {k: resolved[table][k] for k in settings if k in resolved[table]}
            have = stored.get(table) or {}
        else:
            continue  # e.g. a `common` table: spread over the services' tables when the run started
        conflicts += [
            f"{table}.{key}: has {have[key]!r}, planned {want!r}"
            for key, want in wanted.items()
            if key in have and have[key] != want
        ]
    return conflicts


def free_hub() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def train_command(argv: Sequence[str]) -> int:
    """Run `d2sr train ARGV` with a hub port of its own; its exit status. (A Slurm job runs this.)"""
    command = [sys.executable, "-m", "d2sr.cli.main", "train", *argv, "--hub", free_hub()]
    return subprocess.run(command, check=False, env=child_env()).returncode


# --- evaluation of finished runs ------------------------------------------------------------


def needs_evaluation(cfg: ExperimentConfig, run: PlannedRun, runs: Sequence[PlannedRun]) -> bool:
    """A finished run that is no prefix and has no evaluation.json yet, when --evaluate-episodes asks."""
    run_dir = cfg.experiment_dir / run.name
    is_prefix = any(r.branch_from == run.name for r in runs)
    return (
        cfg.evaluate_episodes > 0
        and not is_prefix
        and not (run_dir / EVALUATION_FILE).is_file()
        and finished(run_dir, run.epochs)
    )


def start_evaluation(cfg: ExperimentConfig, run: PlannedRun) -> subprocess.Popen:
    """`d2sr evaluate RUN --episodes N --ship` in the background (every run on the same seeds);
    its output beside the plan."""
    out = open(cfg.experiment_dir / PLAN_DIR / f"{run.name}.evaluate.out", "ab")  # noqa: SIM115 - the child's
    try:
        command = [sys.executable, "-m", "d2sr.cli.main", "evaluate", str(cfg.experiment_dir / run.name)]
        return subprocess.Popen(
            [*command, "--episodes", str(cfg.evaluate_episodes), "--ship"],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=child_env(),
            start_new_session=True,
        )
    finally:
        out.close()


def evaluate_finished(cfg: ExperimentConfig, runs: Sequence[PlannedRun]) -> list[str]:
    """Evaluate every finished run that needs it, one after another; the names that failed."""
    failed = []
    for run in runs:
        if needs_evaluation(cfg, run, runs):
            (cfg.experiment_dir / PLAN_DIR).mkdir(parents=True, exist_ok=True)
            if start_evaluation(cfg, run).wait() != 0:
                failed.append(run.name)
    return failed


# --- launchers ------------------------------------------------------------------------------


class LocalPool:
    """Up to `slots` `d2sr train` processes at a time, one tqdm bar each, fed from their metrics."""

    def __init__(self, cfg: ExperimentConfig) -> None:
        from tqdm import tqdm

        self.cfg = cfg
        self.root = cfg.experiment_dir
        self.slots = cfg.parallel
        self.threads = learner_threads(os.cpu_count() or 1, cfg.parallel)
        self.tqdm = tqdm
        self.running: dict[str, tuple[PlannedRun, subprocess.Popen, Any]] = {}

    def start(self, run: PlannedRun) -> None:
        argv = train_argv(self.cfg, run, self.threads)
        # Beside the plan, not in the run directory: `d2sr train` refuses a non-empty new run dir.
        out = open(self.root / PLAN_DIR / f"{run.name}.out", "ab")  # noqa: SIM115 - handed to the child
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "d2sr.cli.main", "train", *argv, "--hub", free_hub()],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=child_env(),  # a run stops should this process die, however it dies
                start_new_session=True,  # Ctrl-C here stops them in order (SIGTERM), not mid-write
            )
        finally:
            out.close()
        try:  # a resumed or branched run starts its bar where it is, so the rate is its own
            done = int(read_run_curve(self.root / run.name).epoch[-1])
        except (OSError, ValueError, IndexError):
            done = int(self.cfg.switch_epoch) if run.branch_from else 0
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
            curve = read_run_curve(self.root / run.name)
        except (OSError, ValueError):
            return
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
    pending = [r for r in runs if not _kept(root, r)]
    failed: set[str] = set()
    evaluations: dict[str, subprocess.Popen] = {}  # light (one core for seconds): beside the runs
    (root / PLAN_DIR).mkdir(parents=True, exist_ok=True)
    for run in runs:  # kept runs a stop left unevaluated: now, while their checkpoints are here
        if needs_evaluation(cfg, run, runs):
            evaluations[run.name] = start_evaluation(cfg, run)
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
                if run.branch_from and not finished(root / run.branch_from, cfg.switch_epoch):
                    continue  # its prefix is still training
                pending.remove(run)
                pool.start(run)
            for run, code in pool.poll():
                if code != 0 or not finished(root / run.name, run.epochs):
                    failed.add(run.name)
                    pool.tqdm.write(f"{run.name}: stopped (exit {code}); see {root / PLAN_DIR / f'{run.name}.out'}")
                elif needs_evaluation(cfg, run, runs):
                    evaluations[run.name] = start_evaluation(cfg, run)
            for name, proc in list(evaluations.items()):
                if proc.poll() is not None:
                    del evaluations[name]
                    if proc.returncode != 0:
                        pool.tqdm.write(f"{name}: evaluation failed; see {root / PLAN_DIR / f'{name}.evaluate.out'}")
            time.sleep(1.0)
    finally:
        pool.stop()
        for proc in evaluations.values():
            proc.wait()  # seconds: let them finish
        restore_signals()
    if stopping.is_set():
        print(f"stopped; run the same command again to resume ({root})")
        return 0
    if failed:
        print(f"{len(failed)} run(s) did not finish: {', '.join(sorted(failed))}; run the same command again to resume")
        return 1
    return 0


def run_submitit(cfg: ExperimentConfig, runs: list[PlannedRun]) -> int:
    """One job per run through submitit (Slurm, or its local executor on this machine): prefixes
    and unbranched runs first, then the branches of every prefix that finished."""
    try:
        import submitit
    except ImportError:
        print("d2sr experiment: --launcher slurm needs submitit: pip install 'd2sr[slurm]'", file=sys.stderr)
        return 2
    root = cfg.experiment_dir
    folder = root / "submitit" / "%j"
    if cfg.launcher == "slurm":
        executor: Any = submitit.AutoExecutor(folder=folder, cluster="slurm")
        executor.update_parameters(
            timeout_min=cfg.slurm_time_min,
            cpus_per_task=cfg.slurm_cpus,
            gpus_per_node=cfg.slurm_gpus,
            mem_gb=cfg.slurm_mem_gb,
            nodes=1,
            tasks_per_node=1,
            name=f"d2sr-{cfg.experiment}",
        )
        if cfg.slurm_partition:
            executor.update_parameters(slurm_partition=cfg.slurm_partition)
        threads = learner_threads(cfg.slurm_cpus, 1)
    else:
        executor = submitit.LocalExecutor(folder=folder)
        executor.update_parameters(timeout_min=cfg.slurm_time_min)
        threads = learner_threads(os.cpu_count() or 1, 1)
    failed: set[str] = set()
    pending = [r for r in runs if not _kept(root, r)]
    while pending:
        wave = [r for r in pending if not r.branch_from or finished(root / r.branch_from, cfg.switch_epoch)]
        blocked = [r for r in pending if r.branch_from in failed]
        if not wave:
            failed |= {r.name for r in pending}
            break
        jobs = [(run, executor.submit(train_command, train_argv(cfg, run, threads))) for run in wave]
        for run, job in jobs:
            print(f"{run.name}: submitted as job {job.job_id}")
        for run, job in jobs:
            try:
                code = job.result()
            except Exception as err:  # a job that failed or was cancelled: say so, keep the others
                print(f"{run.name}: job {job.job_id} failed: {err}")
                code = 1
            if code != 0 or not finished(root / run.name, run.epochs):
                failed.add(run.name)
        pending = [r for r in pending if r not in wave and r not in blocked]
        failed |= {r.name for r in blocked}
    if failed:
        print(f"{len(failed)} run(s) did not finish: {', '.join(sorted(failed))}; run the same command again to resume")
        return 1
    return 0


def _kept(root: Path, run: PlannedRun) -> bool:
    if finished(root / run.name, run.epochs):
        print(f"{run.name}: finished, kept")
        return True
    return False


def run_experiment(cfg: ExperimentConfig) -> int:
    runs = plan(cfg)
    root = cfg.experiment_dir
    if cfg.dry_run:
        for run in runs:
            print(run.line(root))
    try:
        resolved = {run.name: resolved_settings(cfg, run) for run in runs}
    except ConfigError as err:
        print(f"d2sr experiment: error: {err}", file=sys.stderr)
        return 2
    conflicts = {run.name: found for run in runs if (found := reuse_conflicts(cfg, run, resolved[run.name]))}
    for name, found in conflicts.items():
        log.error("%s exists with other settings than planned: %s", root / name, "; ".join(found))
    if conflicts:
        print(
            f"d2sr experiment: {len(conflicts)} existing run(s) differ from the plan ({', '.join(conflicts)}); "
            "pick another --root, or remove them to train them anew",
            file=sys.stderr,
        )
        return 2
    if cfg.dry_run:
        return 0
    experiment = EXPERIMENTS[cfg.experiment]
    print(f"{cfg.experiment} ({experiment.figure}) on {cfg.env}: {len(runs)} runs in {root}")
    code = run_local(cfg, runs) if cfg.launcher == "local" else run_submitit(cfg, runs)
    if code == 0 and (unevaluated := evaluate_finished(cfg, runs)):  # kept runs, Slurm's, failed tries
        print(f"evaluation failed for {', '.join(unevaluated)}; see {root / PLAN_DIR}/<run>.evaluate.out")
        code = 1
    if code == 0:
        report(root)
        print(f"wrote {root / f'{root.name}.png'} and {root / 'report.md'}")
    return code


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(
        ExperimentConfig, positional(argv, "--experiment"), prog="d2sr experiment", description=ExperimentConfig.__doc__
    )
    setup_logging("warning", "d2sr")
    sys.exit(run_experiment(cfg))
