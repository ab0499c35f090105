"""Logged episodes re-published onto the bus (`d2sr replay-log`): to d2sr/<run>/episodes/<actor
id> with reliable, blocking puts, once a replay of the run is alive, at the recorded pace, a
given rate or as fast as the bus takes them."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from d2sr.core.codec import CodecError, parse
from d2sr.core.config import ServiceConfig
from d2sr.core.episode_log import LoadResult, read_episodes
from d2sr.core.keys import Keys
from d2sr.core.transport import LOCAL_HUB, TransportError, alive, open_session, reliable_publisher
from d2sr.v1.episode_pb2 import Episode


def republish(cfg: ServiceConfig, files: tuple[Path, ...], *, rate: float | None, fast: bool, timeout: float) -> int:
    """Send the episodes of `files` to `cfg.run`'s replay over a session of `cfg` (`d2sr train`'s
    hub unless it says where): `rate` episodes per second, else as fast as the bus takes them
    with `fast`, else at the recorded pace, waiting up to `timeout` s for the replay; the exit
    status of `d2sr replay-log`, its messages printed."""
    keys = Keys(cfg.run)
    if not cfg.connect and cfg.zenoh_config is None:
        cfg.connect = (LOCAL_HUB,)
    try:
        session = open_session(cfg)
    except TransportError as err:
        print(f"d2sr replay-log: {err}", file=sys.stderr)
        return 1
    try:
        deadline = time.monotonic() + timeout
        while not alive(session, f"{keys.root}/alive/replay/*", 0.5):
            if time.monotonic() > deadline:
                print(f"d2sr replay-log: no replay of run {cfg.run!r} alive within {timeout:g} s", file=sys.stderr)
                return 1
            time.sleep(0.2)
        publishers = {}
        sent, skipped = 0, 0
        t0 = time.monotonic()
        first_ns: int | None = None
        for path in files:
            result = LoadResult(path)
            for message in read_episodes(path, result):
                try:
                    episode = parse(Episode, message.data)
                    key = keys.episodes(episode.actor_id)
                except (CodecError, ValueError):
                    skipped += 1
                    continue
                episode.ClearField("stored_phase")  # the receiving replay decides its own phase
                if not fast:
                    if rate is not None:
                        due = sent / rate
                    else:
                        first_ns = message.log_time_ns if first_ns is None else first_ns
                        due = (message.log_time_ns - first_ns) / 1e9
                    time.sleep(max(0.0, due - (time.monotonic() - t0)))
                if key not in publishers:
                    publishers[key] = reliable_publisher(session, key)
                publishers[key].put(episode.SerializeToString())
                sent += 1
            if result.truncated:
                print(f"{path}: ends early ({result.truncated}); sent every complete chunk", file=sys.stderr)
        time.sleep(0.5)  # let the last reliable puts drain before the session closes
        elapsed = time.monotonic() - t0
        print(
            f"sent {sent:,} episodes to run {cfg.run!r} in {elapsed:,.1f} s"
            + (f", {skipped} skipped" if skipped else "")
        )
        return 0
    finally:
        session.close()
