"""`d2sr experiment NAME`: the command; the experiments are `d2sr.experiments`'."""

from __future__ import annotations

import sys

from d2sr.core.config import parse_args
from d2sr.core.python_logging import setup_logging
from d2sr.experiments.config import ExperimentConfig
from d2sr.experiments.launch import run_experiment


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(ExperimentConfig, argv, prog="d2sr experiment", description=ExperimentConfig.__doc__)
    setup_logging("warning", "d2sr")
    sys.exit(run_experiment(cfg))
