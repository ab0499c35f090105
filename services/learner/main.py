"""d2sr-learner: TD3 + HER from the replay, weights broadcast, epochs, switch + reset."""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import threading

from d2sr.core import devices
from d2sr.core.config import LearnerConfig, parse_args
from d2sr.core.python_logging import setup_logging
from d2sr.core.shutdown import stop_on_signals, stop_with_parent
from d2sr.core.transport import TransportError, open_session

log = logging.getLogger("d2sr.learner")


def main(cfg: LearnerConfig, stop: threading.Event | None = None) -> int:
    """Train until `cfg.switch.epochs` epochs are done (0) or `stop` is set / SIGTERM (checkpoint, 0)."""
    import torch  # here, not at import: `d2sr-learner --help` answers without it

    from d2sr.learner.learner import EXIT_TRANSPORT, run

    if stop is None:  # a caller's own `stop` keeps its signals to itself
        stop = threading.Event()
        stop_on_signals(stop)
        stop_with_parent(stop, log)
    try:  # a config built in code, not through validate(), may say `auto` or name a missing GPU
        cfg = dataclasses.replace(cfg, device=devices.resolve(cfg.device))
    except devices.DeviceError as err:
        log.error("%s", err)
        return 2
    if (threads := torch_threads(cfg)) is not None:
        torch.set_num_threads(threads)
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


def torch_threads(cfg: LearnerConfig) -> int | None:
    """The torch threads a standalone learner sets (None: torch's own, from OMP_NUM_THREADS):
    --torch-threads, else OMP_NUM_THREADS, else on a GPU `devices.learner_torch_threads` (one:
    the cores go to the actors) and on the CPU a quarter of the cores. Actors and the replay share
    the cores: an oversubscribed torch thread pool is many times slower than one thread (measured
    83 ms vs 11 ms per batch-256 update on 2 cores). `cfg.device` is resolved."""
    if cfg.torch_threads is not None:
        return cfg.torch_threads
    if "OMP_NUM_THREADS" in os.environ:
        return None
    cores = os.cpu_count() or 1
    if devices.is_cuda(cfg.device):
        return devices.learner_torch_threads(cfg.device, cores, 1)
    return max(1, cores // 4)


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(LearnerConfig, argv, prog="d2sr-learner")
    setup_logging(cfg.log_level, "learner")
    sys.exit(main(cfg))


if __name__ == "__main__":
    cli()
