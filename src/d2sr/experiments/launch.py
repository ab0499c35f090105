"""`d2sr experiment NAME`'s work: the plan checked against what exists, then launched (or
printed, or its status shown), then the figure and report.md of its own finished runs."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

from d2sr.analysis.labels import run_label
from d2sr.analysis.report import report
from d2sr.analysis.results import Selection, run_dirs
from d2sr.core.config import ConfigError
from d2sr.experiments.config import ExperimentConfig
from d2sr.experiments.local import run_local
from d2sr.experiments.plans import PlannedRun, plan
from d2sr.experiments.reuse import resolved_settings, reuse_conflicts
from d2sr.experiments.runs import PLAN_DIR, evaluate_finished, finished, is_prefix
from d2sr.experiments.slurm import run_submitit
from d2sr.experiments.status import print_status
from d2sr.experiments.tables import EXPERIMENTS

log = logging.getLogger("d2sr.experiment")


def run_experiment(cfg: ExperimentConfig) -> int:
    runs = plan(cfg)
    root = cfg.experiment_dir
    if cfg.status:
        return print_status(cfg, runs)
    try:
        resolved = {run.name: resolved_settings(cfg, run) for run in runs}
        error = None
    except ConfigError as err:
        resolved, error = {}, err
    if cfg.dry_run:
        if runs and resolved:
            print(settings_line(cfg, resolved[runs[-1].name]))
        if cfg.sweep:
            axes = " x ".join(
                f"{a[0].partition('=')[0]}={','.join(s.partition('=')[2] for s in a)}" for a in cfg.sweep_axes()
            )
            print(f"grid: {axes}: {len(cfg.grid())} points")
        for run in runs:
            print(run.line(root))
    if error is not None:
        print(f"d2sr experiment: error: {error}", file=sys.stderr)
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
    out = experiment_report(cfg, runs)
    print(f"wrote {out / f'{root.name}.png'} and {out / 'report.md'}")
    return 0


def settings_line(cfg: ExperimentConfig, resolved: dict[str, dict[str, Any]]) -> str:
    """`# ...`: what the runs train with, the named plan's protocol as the options left it."""
    _, protocol = cfg.named_defaults()
    services = [f"{t}.{k}={resolved[t][k]}" for t, values in protocol.items() if t != "train" for k in values]
    evaluated = f"; each finished run evaluated on {cfg.evaluate_episodes} episodes" if cfg.evaluate_episodes else ""
    return (
        f"# {cfg.experiment} on {cfg.env}, profile {cfg.profile}: {cfg.switch.epochs} epochs, switch after epoch "
        f"{cfg.switch.switch_epoch}, {cfg.seeds} seed{'s' if cfg.seeds != 1 else ''}{evaluated}"
        + (f"; {' '.join(services)}" if services else "")
    )


def experiment_report(cfg: ExperimentConfig, runs: list[PlannedRun]) -> Path:
    """The figure and report.md of the experiment's own finished runs: a root may hold another
    experiment's runs too (adaptive's round two beside push-120), and a stop leaves some half
    trained. In the root, or in <root>/<experiment> when the root holds runs of another plan."""
    root = cfg.experiment_dir
    own = [run for run in runs if not is_prefix(run, runs)]  # prefixes come along with their branches
    select = Selection(
        labels=frozenset(run_label(root / run.name) for run in own),
        seeds=frozenset(run.seed for run in own),
        finished=True,
    )
    planned = {run.name for run in runs}
    shared = any(d.name not in planned for d in run_dirs(root))
    out = root / cfg.experiment if shared else root
    try:
        report(root, out_dir=out, select=select)
    except ValueError as err:  # no run of its own has finished yet
        log.warning("no report: %s", err)
    return out
