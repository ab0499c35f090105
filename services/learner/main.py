"""d2sr-learner: TD3 + HER from the replay, weights broadcast, epochs, switch + reset."""

from __future__ import annotations

import logging
import signal
import sys
import threading

import torch
from d2sr.learner.learner import EXIT_TRANSPORT, Learner

from d2sr.core.config import LearnerConfig, parse_args
from d2sr.core.logs import setup_logging
from d2sr.core.transport import TransportError, open_session

log = logging.getLogger("d2sr.learner")


def main(cfg: LearnerConfig, stop: threading.Event | None = None) -> int:
    """Train until `cfg.epochs` epochs are done (0) or `stop` is set / SIGTERM (checkpoint, 0)."""
    if stop is None:
        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda signum, frame: stop.set())
    if cfg.device == "cuda" and not torch.cuda.is_available():
        log.error("--device cuda: no CUDA device is available")
        return 2
    try:
        session = open_session(cfg)
    except TransportError as err:
        log.error("%s", err)
        return EXIT_TRANSPORT
    try:
        return Learner(cfg, session, stop).run()
    finally:
        session.close()


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(LearnerConfig, argv, prog="d2sr-learner")
    setup_logging(cfg.log_level, "learner")
    sys.exit(main(cfg))


if __name__ == "__main__":
    cli()
