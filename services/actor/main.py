"""d2sr-actor: N env worker processes under one supervisor (docs/design.md §5).

d2sr-actor --n 2 --run NAME --env FetchPush-v4
"""

from __future__ import annotations

import logging
import sys
import threading

from d2sr.actor.supervisor import Supervisor
from d2sr.core.config import ActorConfig, parse_args
from d2sr.core.python_logging import setup_logging
from d2sr.core.shutdown import stop_on_signals, stop_with_parent
from d2sr.core.transport import TransportError, zenoh_config

log = logging.getLogger("d2sr.actor")


def main(cfg: ActorConfig, stop: threading.Event | None = None) -> int:
    """Run the workers until `stop` is set (or SIGTERM / SIGINT); returns the exit code."""
    stop = stop if stop is not None else threading.Event()
    stop_on_signals(stop)
    stop_with_parent(stop, log)
    if cfg.listen and cfg.n > 1:
        log.error("--listen %s with --n %d: every worker would bind the same endpoint; use --n 1", cfg.listen, cfg.n)
        return 2
    try:
        zenoh_config(cfg)  # a bad Zenoh config fails here, before any worker starts
    except TransportError as err:
        log.error("%s", err)
        return 1
    supervisor = Supervisor(cfg)
    try:
        supervisor.start()
        log.info(
            "actor ready: run=%s env=%s workers=%d ids=%s pids=%s",
            cfg.run,
            cfg.env,
            cfg.n,
            ",".join(s.actor_id for s in supervisor.slots),
            ",".join(str(p) for p in supervisor.pids()),
        )
        while not stop.wait(0.1):
            supervisor.poll()
            if supervisor.fatal is not None:
                log.error("actor: %s; stopping", supervisor.fatal)
                return 1
    finally:
        supervisor.stop()
    return 0


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(ActorConfig, argv, prog="d2sr-actor")
    setup_logging(cfg.log_level, name="actor")
    sys.exit(main(cfg))


if __name__ == "__main__":
    cli()
