"""Learning curves: one run's curve.png, and the paper-style mean ± std over seeds per method."""

from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np
import yaml

from d2sr.cli.args import positional
from d2sr.core.config import ConfigError, ServiceConfig, parse_args
from d2sr.core.methods import METHODS


@dataclass
class Curve:
    epoch: np.ndarray
    env_steps: np.ndarray
    test_success: np.ndarray
    switch_epoch: int | None
    """First epoch trained in the sparse phase after a switch, if any."""


def read_curve(metrics_csv: Path) -> Curve:
    """The learner's metrics.csv as arrays; ValueError naming what is missing."""
    with open(metrics_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{metrics_csv}: no epochs yet")
    for column in ("epoch", "env_steps", "test_success", "switched"):
        if column not in rows[0]:
            raise ValueError(f"{metrics_csv}: no {column!r} column")
    switched = [r["switched"].strip().lower() in ("1", "true") for r in rows]
    first = next((int(r["epoch"]) for r, s in zip(rows, switched, strict=True) if s), None)
    return Curve(
        epoch=np.array([int(r["epoch"]) for r in rows]),
        env_steps=np.array([float(r["env_steps"]) for r in rows]),
        test_success=np.array([float(r["test_success"]) if r["test_success"] else np.nan for r in rows]),
        switch_epoch=first,
    )


def plot_curve(metrics_csv: Path, out: Path, title: str = "") -> None:
    """Test success vs env steps of one run, the switch marked; written atomically to `out`."""
    curve = read_curve(metrics_csv)
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    ax.plot(curve.env_steps, curve.test_success, marker="o", markersize=2, linewidth=1.2)
    if curve.switch_epoch is not None:
        # The switch happens at the start of its epoch: after the previous row's env steps.
        first = int(np.argmax(curve.epoch == curve.switch_epoch))
        at = curve.env_steps[first - 1] if first > 0 else 0.0
        ax.axvline(
            at, color="tab:red", linestyle="--", linewidth=1, label=f"switch (before epoch {curve.switch_epoch})"
        )
        ax.legend(loc="lower right")
    ax.set(xlabel="env steps", ylabel="test success rate", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)


def plot_runs(run_dirs: list[Path], out: Path, title: str = "", label_by: str = "method") -> dict[str, int]:
    """Mean ± std of test success over the runs of each label vs epoch (as the paper's
    figures); returns the number of seeds per label."""
    groups: dict[str, list[Curve]] = defaultdict(list)
    for run_dir in run_dirs:
        config = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]
        if label_by == "method":
            label = METHODS[config["method"]].paper_name
        elif label_by == "dense_reward":
            label = f"{METHODS[config['method']].paper_name} {config['dense_reward']}"
        else:
            label = f"{METHODS[config['method']].paper_name}{' + noise' if config['noise'] > 0 else ''}"
        groups[label].append(read_curve(run_dir / "metrics.csv"))
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    switch_epochs = set()
    for label, curves in sorted(groups.items()):
        n = min(len(c.epoch) for c in curves)
        success = np.stack([c.test_success[:n] for c in curves])
        epochs = curves[0].epoch[:n]
        mean, std = np.nanmean(success, axis=0), np.nanstd(success, axis=0)
        ax.plot(epochs, mean, label=f"{label} (n={len(curves)})", linewidth=1.4)
        ax.fill_between(epochs, mean - std, mean + std, alpha=0.2)
        switch_epochs |= {c.switch_epoch for c in curves if c.switch_epoch is not None}
    for epoch in sorted(switch_epochs):
        ax.axvline(epoch, color="grey", linestyle="--", linewidth=0.8)
    ax.set(xlabel="epoch", ylabel="test success rate", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return {label: len(curves) for label, curves in groups.items()}


@dataclass
class PlotConfig(ServiceConfig):
    """Plot mean ± std test success over seeds per method, as the paper's figures.

    Examples:
      d2sr plot runs/baselines/* --out baselines.png
      d2sr plot runs/dense-rewards/* --label-by dense_reward --out rewards.png
    """

    run_dirs: tuple[Path, ...] = ()
    """Run directories (each with config.yaml and metrics.csv)."""
    out: Path = Path("comparison.png")
    """PNG file to write."""
    title: str = ""
    """Figure title."""
    label_by: str = "method"
    """Group runs by: method, dense_reward or noise."""

    def validate(self) -> None:
        if not self.run_dirs:
            raise ConfigError("give at least one run directory")
        for run_dir in self.run_dirs:
            for name in ("config.yaml", "metrics.csv"):
                if not (Path(run_dir) / name).is_file():
                    raise ConfigError(f"{run_dir}: no {name} (not a finished or running d2sr run directory)")
        if self.label_by not in ("method", "dense_reward", "noise"):
            raise ConfigError(f"label_by must be method, dense_reward or noise, got {self.label_by!r}")


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(PlotConfig, positional(argv, "--run-dirs"), prog="d2sr plot", description=PlotConfig.__doc__)
    counts = plot_runs([Path(d) for d in cfg.run_dirs], cfg.out, cfg.title, cfg.label_by)
    print(f"wrote {cfg.out}: " + ", ".join(f"{k} ({v} seeds)" for k, v in sorted(counts.items())))
