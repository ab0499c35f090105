"""d2sr-learner: TD3 + HER from the replay, weights broadcast, epochs, switch + reset."""

from __future__ import annotations

import logging
import os
import sys
import threading

from d2sr.core import devices
from d2sr.core.config import LearnerConfig, parse_args
from d2sr.core.logs import setup_logging
from d2sr.core.shutdown import stop_on_signals, stop_with_parent
from d2sr.core.transport import TransportError, open_session

log = logging.getLogger("d2sr.learner")


def main(cfg: LearnerConfig, stop: threading.Event | None = None) -> int:
    """Train until `cfg.epochs` epochs are done (0) or `stop` is set / SIGTERM (checkpoint, 0)."""
    import torch  # here, not at import: `d2sr-learner --help` answers without it

    from d2sr.learner.learner import EXIT_TRANSPORT, run

    if stop is None:  # a caller's own `stop` keeps its signals to itself
        stop = threading.Event()
        stop_on_signals(stop)
        stop_with_parent(stop, log)
    try:
        devices.resolve(cfg.device)
    except devices.DeviceError as err:  # a config built in code, not through validate()
        log.error("%s", err)
        return 2
    if cfg.torch_threads is not None:
        torch.set_num_threads(cfg.torch_threads)
    elif cfg.device == "cpu" and "OMP_NUM_THREADS" not in os.environ:
        # Actors and the replay share the cores: an oversubscribed torch thread pool is many
        # times slower than one thread (measured 83 ms vs 11 ms per batch-256 update on 2 cores).
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // 4))
    log.debug("torch threads: %d", torch.get_num_threads())
    try:
        session = open_session(cfg)
    except TransportError as err:
        log.error("%s", err)
        return EXIT_TRANSPORT
    try:
        return run(cfg, session, stop)
    finally:
        session.close()


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(LearnerConfig, argv, prog="d2sr-learner")
    setup_logging(cfg.log_level, "learner")
    sys.exit(main(cfg))


if __name__ == "__main__":
    cli()
