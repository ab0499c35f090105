"""`d2sr train`: the command; a resumed run's config.yaml read first, then the flags
(`d2sr.training.config.TrainConfig`), then `d2sr.training.local.train`."""

from __future__ import annotations

import sys
from pathlib import Path

from d2sr.core.config import parse_args
from d2sr.core.python_logging import setup_logging
from d2sr.core.run_dir import CONFIG_FILE
from d2sr.training.config import TrainConfig
from d2sr.training.local import train


def cli(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    resume = _resume_dir(argv)
    if resume is not None and (resume / CONFIG_FILE).is_file() and "--config" not in argv:
        # A resumed run reuses its resolved settings; flags given now still override them.
        argv = ["--config", str(resume / CONFIG_FILE), *argv]
    cfg = parse_args(TrainConfig, argv, prog="d2sr train", description=TrainConfig.__doc__)
    setup_logging(cfg.log_level if cfg.log_level != "info" else "warning", "d2sr")
    sys.exit(train(cfg))


def _resume_dir(argv: list[str]) -> Path | None:
    for i, arg in enumerate(argv):
        if arg == "--resume" and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith("--resume="):
            return Path(arg.split("=", 1)[1])
    return None
