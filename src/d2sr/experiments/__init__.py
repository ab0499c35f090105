"""The experiments of `d2sr experiment`: the paper's comparisons (section VI), one run
directory per (variant, seed), resumable, branched at the switch, run N at a time here or as
Slurm jobs, then the paper-style figure and report; `--status` shows where each run is.

Branching: Dense, D2S, D2S + recompute, D2S + Reset and D2SR are the same run until the switch
epoch. Per seed (and dense reward and noise), that prefix trains once (`prefix-...-s<seed>`,
method dense, `switch_epoch` epochs); every such variant then continues from its checkpoint
and episode log (`d2sr train --branch-from`), so all start from the identical buffer,
networks, normaliser and RNG state. Sparse shares no prefix and trains from scratch.

Modules: `tables` (the experiments' variants and protocols), `config` (ExperimentConfig),
`plans` (the plan: its runs and prefixes), `reuse` (a run's settings and how an existing one
differs), `runs` (a run on disk and as a `d2sr train` command), `local` and `slurm` (the
launchers), `status` (`--status`), `launch` (the experiment from plan to report).
"""

from d2sr.experiments.config import ExperimentConfig, Launcher
from d2sr.experiments.launch import run_experiment
from d2sr.experiments.local import LocalPool, run_local
from d2sr.experiments.plans import PlannedRun, plan
from d2sr.experiments.reuse import (
    EXPERIMENT_ONLY,
    NOT_IN_FILE,
    REUSE_IGNORES,
    planned_settings,
    resolved_settings,
    reuse_conflicts,
)
from d2sr.experiments.runs import (
    PLAN_DIR,
    evaluate_finished,
    finished,
    free_hub,
    needs_evaluation,
    start_evaluation,
    train_argv,
)
from d2sr.experiments.slurm import run_submitit, submit_slurm
from d2sr.experiments.status import RunStatus, experiment_status, print_status
from d2sr.experiments.tables import EXPERIMENTS, PAPER_NOISE, Experiment, ExperimentName, Variant

__all__ = [
    "EXPERIMENTS",
    "EXPERIMENT_ONLY",
    "NOT_IN_FILE",
    "PAPER_NOISE",
    "PLAN_DIR",
    "REUSE_IGNORES",
    "Experiment",
    "ExperimentConfig",
    "ExperimentName",
    "Launcher",
    "LocalPool",
    "PlannedRun",
    "RunStatus",
    "Variant",
    "evaluate_finished",
    "experiment_status",
    "finished",
    "free_hub",
    "needs_evaluation",
    "plan",
    "planned_settings",
    "print_status",
    "resolved_settings",
    "reuse_conflicts",
    "run_experiment",
    "run_local",
    "run_submitit",
    "start_evaluation",
    "submit_slurm",
    "train_argv",
]
