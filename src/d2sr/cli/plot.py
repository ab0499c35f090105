"""`d2sr plot RUN_DIR...`: the command's arguments; the figure is `d2sr.analysis.plots`'."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from d2sr.analysis.plots import LabelBy, XAxis, plot_runs
from d2sr.core.config import ConfigError, parse_command
from d2sr.core.run_dir import CONFIG_FILE, METRICS_FILE

log = logging.getLogger("d2sr.plot")


@dataclass
class PlotConfig:
    """Plot mean ± std test success over seeds per variant, as the paper's figures. Branches
    are joined to their prefix run, which is not drawn on its own.

    Examples:
      d2sr plot runs/baselines/*/ --out baselines.png
      d2sr plot runs/baselines/*/ --x env_steps --out baselines-steps.png
      d2sr plot runs/dense-rewards/*/ --label-by dense_reward --out rewards.png
    """

    run_dirs: Annotated[tyro.conf.Positional[tuple[Path, ...]], tyro.conf.arg(metavar="RUN_DIR...")] = ()
    """Run directories (each with config.yaml and metrics.csv)."""
    out: Path = Path("comparison.png")
    """PNG file to write."""
    title: str = ""
    """Figure title."""
    label_by: LabelBy = "label"
    """Group runs by: label (the run directory's name without -s<seed>), method, dense_reward or noise."""
    x: XAxis = "epoch"
    """x axis: epoch, env_steps or updates (the learner's, warm-ups included)."""

    def validate(self) -> None:
        # A shell glob over an experiment folder (runs/baselines/*) also matches its figure and
        # report.md; those are files, not runs, and are passed over.
        files = [d for d in self.run_dirs if Path(d).is_file()]
        if files:
            log.warning("not run directories, left out: %s", ", ".join(map(str, files)))
        self.run_dirs = tuple(d for d in self.run_dirs if not Path(d).is_file())
        if not self.run_dirs:
            raise ConfigError("give at least one run directory")
        for run_dir in self.run_dirs:
            for name in (CONFIG_FILE, METRICS_FILE):
                if not (Path(run_dir) / name).is_file():
                    raise ConfigError(f"{run_dir}: no {name} (not a finished or running d2sr run directory)")
        if self.label_by not in ("label", "method", "dense_reward", "noise"):
            raise ConfigError(f"label_by must be label, method, dense_reward or noise, got {self.label_by!r}")


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(PlotConfig, argv, prog="d2sr plot")
    try:
        counts = plot_runs([Path(d) for d in cfg.run_dirs], cfg.out, cfg.title, cfg.label_by, cfg.x)
    except ValueError as err:
        raise SystemExit(f"d2sr plot: error: {err}") from None
    print(f"wrote {cfg.out}: " + ", ".join(f"{k} ({v} seed{'s' if v != 1 else ''})" for k, v in sorted(counts.items())))
