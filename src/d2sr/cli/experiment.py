"""`d2sr experiment`: the paper's comparisons (section VI), one run directory per
(variant, seed), resumable, then the paper-style figure."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from d2sr.cli.args import positional
from d2sr.cli.plot import plot_runs, read_curve
from d2sr.cli.train import CONFIG_FILE, TrainConfig, train
from d2sr.core.config import ConfigError, parse_args
from d2sr.core.logs import setup_logging

ExperimentName = Literal["baselines", "ablation", "dense-rewards", "noise"]


@dataclass(frozen=True)
class Variant:
    label: str
    method: str
    dense_reward: str = "r3"
    noise: float = 0.0


EXPERIMENTS: dict[str, tuple[str, tuple[Variant, ...]]] = {
    # name: (group runs in the figure by, variants)
    "baselines": ("method", (Variant("dense", "dense"), Variant("sparse", "sparse"), Variant("d2s", "d2s"), Variant("d2sr", "d2sr"))),
    "ablation": ("method", (Variant("d2s-recompute", "d2s-recompute"), Variant("d2s-reset", "d2s-reset"), Variant("d2sr", "d2sr"))),
    "dense-rewards": ("dense_reward", tuple(Variant(f"d2sr-{r}", "d2sr", dense_reward=r) for r in ("r1", "r2", "r3", "r4"))),
    "noise": ("noise", (Variant("d2sr", "d2sr"), Variant("d2sr-noise", "d2sr", noise=0.01))),
}  # fmt: skip


@dataclass
class ExperimentConfig(TrainConfig):
    """Run one of the paper's comparisons over seeds, then plot mean ± std per variant.

    baselines: Dense, Sparse, D2S, D2SR. ablation: D2S+Sparse Reward, D2S+Reset Net, D2SR.
    dense-rewards: D2SR with r1..r4. noise: D2SR without and with noise 0.01.
    Each (variant, seed) trains in runs/<experiment>/<variant>-s<seed>; finished runs are kept,
    stopped ones resumed. The experiment sets method, dense reward, noise and seed itself.

    Examples:
      d2sr experiment baselines --seeds 3 --profile cpu
      d2sr experiment dense-rewards --seeds 2 --env FetchReach-v4 --epochs 10 --switch-epoch 5
    """

    experiment: ExperimentName = "baselines"
    """Which comparison."""
    seeds: int = 3
    """Seeds per variant (0 .. seeds-1)."""

    def validate(self) -> None:
        super().validate()
        if self.seeds <= 0:
            raise ConfigError(f"seeds must be > 0, got {self.seeds}")


def finished(run_dir: Path, epochs: int) -> bool:
    try:
        return len(read_curve(run_dir / "metrics.csv").epoch) >= epochs
    except (OSError, ValueError):
        return False


def run_experiment(cfg: ExperimentConfig) -> int:
    group_by, variants = EXPERIMENTS[cfg.experiment]
    root = cfg.runs_dir / cfg.experiment
    run_dirs = []
    for variant in variants:
        for seed in range(cfg.seeds):
            name = f"{variant.label}-s{seed}"
            run_dir = root / name
            run_dirs.append(run_dir)
            if finished(run_dir, cfg.epochs):
                print(f"{cfg.experiment}/{name}: finished, kept")
                continue
            resume = run_dir if (run_dir / CONFIG_FILE).is_file() else None
            print(f"{cfg.experiment}/{name}: {'resuming' if resume else 'training'}")
            fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(TrainConfig)}
            run_cfg = dataclasses.replace(
                TrainConfig(**fields),
                run=name,
                runs_dir=root,
                resume=resume,
                method=variant.method,  # type: ignore[arg-type]
                dense_reward=variant.dense_reward,  # type: ignore[arg-type]
                noise=variant.noise,
                seed=seed,
            )
            code = train(run_cfg)
            if code != 0 or not finished(run_dir, cfg.epochs):
                print(f"{cfg.experiment}/{name}: stopped (exit {code}); run the same command again to resume")
                return code or 1
    out = root / f"{cfg.experiment}.png"
    counts = plot_runs(run_dirs, out, title=f"{cfg.experiment} on {cfg.env}", label_by=group_by)
    print(f"wrote {out}: " + ", ".join(f"{k} ({v} seeds)" for k, v in sorted(counts.items())))
    return 0


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(
        ExperimentConfig, positional(argv, "--experiment"), prog="d2sr experiment", description=ExperimentConfig.__doc__
    )
    setup_logging("warning", "d2sr")
    sys.exit(run_experiment(cfg))
