"""Entry point of d2sr-replay: `main(cfg, stop)` runs the service until stopped; `cli()` parses flags."""

from __future__ import annotations

import logging
import sys
import threading
from pathlib import Path

import yaml
import zenoh

from d2sr.core import provenance
from d2sr.core.config import ReplayConfig, parse_args, to_dict
from d2sr.core.envs import make_env
from d2sr.core.episode_log import CONFIG_METADATA, PLUGINS_METADATA, PROVENANCE_METADATA, EpisodeLog
from d2sr.core.keys import Keys
from d2sr.core.methods import phase_name
from d2sr.core.plugins import probe_reward
from d2sr.core.python_logging import setup_logging
from d2sr.core.rewards import PluginReward, reward
from d2sr.core.run_dir import CONFIG_FILE
from d2sr.core.shutdown import stop_on_signals, stop_with_parent
from d2sr.core.transport import DuplicateServiceWatch, TransportError, open_session
from d2sr.replay.server import ReplayServer
from d2sr.replay.state_machine import ReplayStateMachine

log = logging.getLogger("d2sr.replay")

EXIT_BAD_SETTINGS = 2
"""Settings it cannot run with, or a dense reward plug-in that failed on a batch: not retried."""
EXIT_REFUSED = 3
"""Another replay of the run is alive."""


def main(cfg: ReplayConfig, stop: threading.Event | None = None) -> int:
    stop = stop if stop is not None else threading.Event()
    stop_on_signals(stop, log)
    stop_with_parent(stop, log)
    try:
        core = ReplayStateMachine(cfg)
        probe_dense_reward(cfg)
    except ValueError as err:  # PluginError included
        log.error("replay: refusing to start: %s", err)
        return EXIT_BAD_SETTINGS
    try:
        session = open_session(cfg)
    except TransportError as err:
        log.error("replay: %s", err)
        return 1
    try:
        # One replay a run: a second would take the episodes and answer the learner too. Checked
        # before the record file is made, so a refused replay leaves the run directory as it was.
        duplicate_watch = DuplicateServiceWatch(session, Keys(cfg.run), "replay")
        try:
            others = duplicate_watch.wait(stop=stop)
        finally:
            duplicate_watch.close()
        if others:
            log.error("replay: refusing to start: %s", duplicate_watch.refusal(cfg.run, others))
            return EXIT_REFUSED
        if stop.is_set():
            return 0
        return _serve(cfg, core, session, stop)
    finally:
        session.close()


def probe_dense_reward(cfg: ReplayConfig) -> None:
    """A dense reward plug-in is called once on states drawn from the env's own observation space
    before anything is stored (PluginError if its result is not as promised); the table's are not."""
    dense = reward(cfg.rewards.dense_reward)
    if isinstance(dense, PluginReward) and cfg.env is not None:
        env = make_env(cfg.env)
        try:
            probe_reward(dense.plugin, env.observation_space)
        finally:
            env.close()
        log.info("dense reward %s (%s) passed its probe", dense.name, dense.formula)


def _serve(cfg: ReplayConfig, core: ReplayStateMachine, session: zenoh.Session, stop: threading.Event) -> int:
    if cfg.load:
        core.load(cfg.load)
    if cfg.record is not None:
        try:
            core.record = EpisodeLog(cfg.record)
        except OSError as err:
            log.error("replay: cannot record to %s: %s", cfg.record, err)
            return 1
        core.record.add_metadata(
            PROVENANCE_METADATA,
            provenance.flat(
                provenance.collect(run=cfg.run, start=cfg.streams.start, seed=cfg.seed, method=cfg.rewards.method)
            ),
        )
        run_config = Path(cfg.record).parent / CONFIG_FILE
        settings = {"replay": yaml.safe_dump(to_dict(cfg), sort_keys=False)}
        if run_config.is_file():  # d2sr train wrote it for this start before starting the replay
            settings[CONFIG_FILE] = run_config.read_text()
        core.record.add_metadata(CONFIG_METADATA, settings)
        if isinstance(dense := reward(cfg.rewards.dense_reward), PluginReward):
            found = dense.plugin.found
            record = {"dense_reward": found.ref, **{f"dense_reward.{k}": v for k, v in found.provenance().items()}}
            core.record.add_metadata(PLUGINS_METADATA, record)
        log.info("recording accepted episodes to %s", core.record.path)
    server = ReplayServer(core, session)
    try:
        server.declare()
        stats = core.stats()
        log.info(
            "replay ready: run=%s method=%s dense_reward=%s phase=%s capacity=%d transitions, %d episodes loaded, "
            "updates_per_episode=%g min_size_to_sample=%d error_buffer=%g updates rate_limit=%s",
            cfg.run,
            cfg.rewards.method,
            cfg.rewards.dense_reward,
            phase_name(core.phase),
            stats.capacity_transitions,
            stats.episodes,
            core.limiter.updates_per_episode,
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
    if server.failure is not None:
        return EXIT_BAD_SETTINGS
    log.info("replay stopped")
    return 0


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(ReplayConfig, argv, prog="d2sr-replay")
    setup_logging(cfg.log_level, "d2sr-replay")
    sys.exit(main(cfg))


if __name__ == "__main__":
    cli()
