"""`d2sr report DIR`: the command's arguments; the report is `d2sr.analysis.report`'s."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from d2sr.analysis.labels import run_label, run_seed
from d2sr.analysis.plots import Reference, XAxis
from d2sr.analysis.report import REPORT_FILE, report
from d2sr.analysis.results import Selection, run_dirs
from d2sr.core.config import ConfigError, parse_command
from d2sr.core.python_logging import setup_logging
from d2sr.core.run_dir import CONFIG_FILE


@dataclass
class ReportConfig:
    """Summarise an experiment folder: the paper-style figure and report.md (test success per
    variant at fixed epochs, and one row per run), every number read from the run directories.

    Default epochs: the last before the switch, 5 after it, and the final one. A subfolder
    without metrics.csv is left out with a warning; a branch whose prefix is missing is an error.

    Examples:
      d2sr report runs/baselines
      d2sr report docs/results/baselines --epochs 20,25,60
      d2sr report runs/ablation --x env_steps
      d2sr report docs/results/push-120 --variants d2sr sparse d2sr-warmup --seeds 1-3 --out adaptive
    """

    experiment_dir: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="EXPERIMENT_DIR")]
    """Experiment folder: one run directory per (variant, seed), prefix runs beside their branches."""
    epochs: str = ""
    """Comma-separated epochs for the variant table, e.g. 20,25,60 (default: before, soon after the switch, final)."""
    x: XAxis = "epoch"
    """x axis of the figure: epoch, env_steps or updates (the learner's, warm-ups included)."""
    seed_lines: bool = False
    """Draw each seed's curve too, thin, beside its method's mean ± std."""
    reference: str = ""
    """A published result to mark, X:SUCCESS:TEXT (X in the figure's x units), e.g. '540000:0.9:DRLib Sparse'."""
    out: Path | None = None
    """Folder for the figure and report.md (default: the experiment folder), so that a regenerated report need not rewrite tracked files."""
    variants: tuple[str, ...] = ()
    """Only these variant labels, as the run directories are named (e.g. d2sr sparse d2sr-warmup); their prefixes come along (default: all)."""
    seeds: str = ""
    """Only these seeds: comma-separated, ranges allowed, e.g. 1-3 or 0,2 (default: all)."""
    finished: bool = False
    """Only the runs that trained all their epochs (an experiment still running: no half-trained run shown)."""

    def validate(self) -> None:
        if self.reference:
            try:
                Reference.parse(self.reference)
            except ValueError as err:
                raise ConfigError(str(err)) from None
        d = Path(self.experiment_dir)
        if not d.is_dir():
            raise ConfigError(f"{d}: no such directory")
        dirs = run_dirs(d)
        if not dirs:
            raise ConfigError(f"{d}: no run directories (subfolders with a {CONFIG_FILE})")
        self.epoch_list()
        labels = sorted({run_label(r) for r in dirs})
        unknown = [v for v in self.variants if v not in labels]
        if unknown:
            raise ConfigError(f"--variants {' '.join(unknown)}: {d} has {', '.join(labels)}")
        seeds = self.seed_set()
        if seeds is not None and not seeds & {run_seed(r) for r in dirs}:
            raise ConfigError(f"--seeds {self.seeds}: no run directory of {d} has one of them")

    def seed_set(self) -> frozenset[int] | None:
        """--seeds as numbers (None: all); ConfigError if it is not whole numbers and ranges."""
        text = self.seeds.replace(" ", "")
        if not text:
            return None
        seeds: set[int] = set()
        try:
            for part in filter(None, text.split(",")):
                low, _, high = part.partition("-")
                seeds.update(range(int(low), int(high or low) + 1))
        except ValueError:
            raise ConfigError(f"--seeds takes whole numbers and ranges, e.g. 1-3 or 0,2, got {self.seeds!r}") from None
        if not seeds:
            raise ConfigError(f"--seeds names no seed: {self.seeds!r}")
        return frozenset(seeds)

    def selection(self) -> Selection | None:
        labels, seeds = frozenset(self.variants) or None, self.seed_set()
        if labels is None and seeds is None and not self.finished:
            return None
        return Selection(labels, seeds, self.finished)

    def epoch_list(self) -> list[int] | None:
        """--epochs as numbers; ConfigError if one is not a positive integer."""
        if not self.epochs.strip():
            return None
        try:
            epochs = [int(e) for e in self.epochs.replace(" ", "").split(",") if e]
        except ValueError:
            raise ConfigError(f"--epochs takes comma-separated whole numbers, got {self.epochs!r}") from None
        if not epochs or min(epochs) < 1:
            raise ConfigError(f"--epochs must be >= 1, got {self.epochs!r}")
        return epochs


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(ReportConfig, argv, prog="d2sr report")
    setup_logging("warning", "d2sr")
    try:
        reference = Reference.parse(cfg.reference) if cfg.reference else None
        text = report(
            cfg.experiment_dir,
            cfg.epoch_list(),
            cfg.x,
            seed_lines=cfg.seed_lines,
            reference=reference,
            out_dir=cfg.out,
            select=cfg.selection(),
        )
    except (OSError, ValueError) as err:
        print(f"d2sr report: error: {err}", file=sys.stderr)
        sys.exit(1)
    sys.stdout.write(text)
    name, out = Path(cfg.experiment_dir).resolve().name, cfg.out or Path(cfg.experiment_dir)
    print(f"wrote {out / f'{name}.png'} and {out / REPORT_FILE}", file=sys.stderr)
