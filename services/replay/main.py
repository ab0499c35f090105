"""Entry point of d2sr-replay: `main(cfg, stop)` runs the service until stopped; `cli()` parses flags."""

from __future__ import annotations

import logging
import sys
import threading

from d2sr.core.config import ReplayConfig, parse_args
from d2sr.core.episode_log import EpisodeLog
from d2sr.core.logs import setup_logging
from d2sr.core.methods import phase_name
from d2sr.core.shutdown import stop_on_signals
from d2sr.core.transport import TransportError, open_session
from d2sr.replay.core import ReplayCore
from d2sr.replay.server import ReplayServer

log = logging.getLogger("d2sr.replay")


def main(cfg: ReplayConfig, stop: threading.Event | None = None) -> int:
    stop = stop if stop is not None else threading.Event()
    stop_on_signals(stop, log)
    try:
        core = ReplayCore(cfg)
    except ValueError as err:
        log.error("replay: refusing to start: %s", err)
        return 2
    if cfg.load:
        core.load(cfg.load)
    if cfg.record is not None:
        try:
            core.record = EpisodeLog(cfg.record)
        except OSError as err:
            log.error("replay: cannot record to %s: %s", cfg.record, err)
            return 1
        log.info("recording accepted episodes to %s", core.record.path)
    try:
        session = open_session(cfg)
    except TransportError as err:
        log.error("replay: %s", err)
        if core.record is not None:
            core.record.close()
        return 1
    server = ReplayServer(core, session)
    try:
        server.declare()
        stats = core.stats()
        log.info(
            "replay ready: run=%s method=%s dense_reward=%s phase=%s capacity=%d transitions, %d episodes loaded, "
            "samples_per_insert=%g min_size_to_sample=%d error_buffer=%g rate_limit=%s",
            cfg.run,
            cfg.method,
            cfg.dense_reward,
            phase_name(core.phase),
            stats.capacity_transitions,
            stats.episodes,
            core.limiter.samples_per_insert,
            core.limiter.min_size_to_sample,
            core.limiter.error_buffer,
            cfg.rate_limit,
        )
        server.run(stop)
    finally:
        server.close()
        if core.record is not None:
            core.record.close()
            log.info("record: %d episodes in %s", core.record.written, core.record.path)
        session.close()
    log.info("replay stopped")
    return 0


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(ReplayConfig, argv, prog="d2sr-replay")
    setup_logging(cfg.log_level, "d2sr-replay")
    sys.exit(main(cfg))


if __name__ == "__main__":
    cli()
