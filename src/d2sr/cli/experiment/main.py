"""`d2sr experiment NAME`: check the plan against what exists, then launch it (or print it, or
its status), then the figure and report.md."""

from __future__ import annotations

import logging
import sys

from d2sr.cli.experiment.config import ExperimentConfig
from d2sr.cli.experiment.local import run_local
from d2sr.cli.experiment.plans import EXPERIMENTS, plan
from d2sr.cli.experiment.reuse import resolved_settings, reuse_conflicts
from d2sr.cli.experiment.runs import PLAN_DIR, evaluate_finished, finished
from d2sr.cli.experiment.slurm import run_submitit
from d2sr.cli.experiment.status import print_status
from d2sr.cli.report import report
from d2sr.core.config import ConfigError, parse_args
from d2sr.core.logs import setup_logging

log = logging.getLogger("d2sr.experiment")


def run_experiment(cfg: ExperimentConfig) -> int:
    runs = plan(cfg)
    root = cfg.experiment_dir
    if cfg.status:
        return print_status(cfg, runs)
    if cfg.dry_run:
        if cfg.sweep:
            axes = " x ".join(
                f"{a[0].partition('=')[0]}={','.join(s.partition('=')[2] for s in a)}" for a in cfg.sweep_axes()
            )
            print(f"grid: {axes}: {len(cfg.grid())} points")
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
    if code != 0 or (cfg.launcher == "slurm" and not all(finished(root / run.name, run.epochs) for run in runs)):
        return code  # a failure, or Slurm jobs still to run: the report waits for them
    if unevaluated := evaluate_finished(cfg, runs):  # kept runs, failed tries
        print(f"evaluation failed for {', '.join(unevaluated)}; see {root / PLAN_DIR}/<run>.evaluate.out")
        return 1
    report(root)
    print(f"wrote {root / f'{root.name}.png'} and {root / 'report.md'}")
    return 0


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(ExperimentConfig, argv, prog="d2sr experiment", description=ExperimentConfig.__doc__)
    setup_logging("warning", "d2sr")
    sys.exit(run_experiment(cfg))
