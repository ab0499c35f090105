"""MCAP episode logs: `d2sr inspect` summarises them, `d2sr replay-log` re-publishes them."""

from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro
from mcap.writer import MCAP0_MAGIC

from d2sr.core.codec import CodecError, decode, parse
from d2sr.core.config import ConfigError, ServiceConfig, parse_args, parse_command
from d2sr.core.envs import UnknownEnvError, env_spec
from d2sr.core.episode_log import LoadResult, read_episodes
from d2sr.core.keys import Keys
from d2sr.core.logs import setup_logging
from d2sr.core.methods import phase_name
from d2sr.core.transport import LOCAL_HUB, TransportError, alive, open_session, reliable_publisher
from d2sr.replay.quality import episode_quality
from d2sr.v1.episode_pb2 import Episode


def check_mcap_files(files: tuple[Path, ...]) -> None:
    if not files:
        raise ConfigError("give at least one MCAP file")
    for f in files:
        if not Path(f).is_file():
            raise ConfigError(f"no such MCAP file: {f}")
        with open(f, "rb") as handle:
            if handle.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise ConfigError(f"{f}: not an MCAP file (d2sr-replay --record writes them: episodes*.mcap)")


@dataclass
class InspectConfig:
    """Summarise MCAP episode logs: episodes, envs, actors, phases, success rate, the replay's
    sample-quality indicators (episodes that moved the object, that reached the goal), time span.

    Examples:
      d2sr inspect runs/default/episodes.mcap
      d2sr inspect runs/exp/episodes*.mcap
    """

    files: Annotated[tyro.conf.Positional[tuple[Path, ...]], tyro.conf.arg(metavar="MCAP...")]
    """MCAP files written by d2sr-replay --record."""

    def validate(self) -> None:
        check_mcap_files(self.files)


def inspect(files: list[Path]) -> str:
    lines = []
    for path in files:
        result = LoadResult(path)
        envs: Counter[str] = Counter()
        actors: Counter[str] = Counter()
        phases: Counter[str] = Counter()
        stored: Counter[str] = Counter()
        successes, steps, bad, moved, movable = 0, 0, 0, 0, 0
        first_ns = last_ns = None
        for message in read_episodes(path, result):
            try:
                episode = parse(Episode, message.data)
                success = decode(episode.is_success, "is_success", dtype=np.float32)
            except CodecError:
                bad += 1
                continue
            envs[episode.env_id] += 1
            actors[episode.actor_id] += 1
            phases[phase_name(episode.phase)] += 1
            stored[phase_name(episode.stored_phase)] += 1
            successes += int(success.size > 0 and success[-1] > 0.5)
            steps += success.size
            try:
                spec = env_spec(episode.env_id)
                if spec.has_object and success.size:
                    goals = decode(
                        episode.achieved_goal, "achieved_goal", dtype=np.float32, shape=(None, spec.goal_dim)
                    )
                    moved += int(bool(episode_quality(goals, success, spec).moved))
                    movable += 1
            except (UnknownEnvError, CodecError):
                pass  # counted by env above; its indicators are unknown
            first_ns = message.log_time_ns if first_ns is None else min(first_ns, message.log_time_ns)
            last_ns = message.log_time_ns if last_ns is None else max(last_ns, message.log_time_ns)
        n = sum(envs.values())
        lines.append(f"{path}: {n:,} episodes, {steps:,} steps" + (f", {bad} undecodable" if bad else ""))
        if n:
            span = (last_ns - first_ns) / 1e9
            start = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(first_ns / 1e9))
            lines += [
                "  envs:    " + ", ".join(f"{k} ({v})" for k, v in envs.most_common()),
                f"  actors:  {len(actors)}: " + ", ".join(f"{k} ({v})" for k, v in sorted(actors.items())),
                "  phase of the collecting policy: " + ", ".join(f"{k} ({v})" for k, v in phases.most_common()),
                "  phase stored with:              " + ", ".join(f"{k} ({v})" for k, v in stored.most_common()),
                f"  success rate (last step): {successes / n:.3f}",
                f"  sample quality: {successes:,} reached the goal"
                + (f", {moved:,} of {movable:,} moved the object ({moved / movable:.3f})" if movable else ""),
                f"  time span: {span:,.1f} s from {start} UTC",
            ]
        if result.truncated:
            lines.append(f"  note: the file ends early ({result.truncated}); every complete chunk was read")
    return "\n".join(lines)


def inspect_cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(InspectConfig, argv, prog="d2sr inspect")
    print(inspect(list(cfg.files)))


@dataclass
class ReplayLogConfig(ServiceConfig):
    """Re-publish logged episodes onto the bus, to feed a fresh replay or another run.

    Episodes go to d2sr/<run>/episodes/<actor id> with reliable, blocking puts, once a replay of
    the run is alive. By default they keep the recorded pace.

    Examples:
      d2sr replay-log runs/default/episodes.mcap --run fresh --fast
      d2sr replay-log old.mcap --rate 20      # 20 episodes per second
    """

    files: Annotated[tyro.conf.Positional[tuple[Path, ...]], tyro.conf.arg(metavar="MCAP...")] = ()
    """MCAP files written by d2sr-replay --record."""
    rate: float | None = None
    """Episodes per second (default: the recorded pace)."""
    fast: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """As fast as the bus takes them."""
    timeout: float = 30.0
    """Seconds to wait for a replay of the run to be alive."""

    def validate(self) -> None:
        super().validate()
        check_mcap_files(self.files)
        if self.rate is not None and not self.rate > 0:
            raise ConfigError(f"rate must be > 0 episodes/s, got {self.rate}")
        if self.rate is not None and self.fast:
            raise ConfigError("give --rate or --fast, not both")


def replay_log(cfg: ReplayLogConfig) -> int:
    keys = Keys(cfg.run)
    if not cfg.connect and cfg.zenoh_config is None:
        cfg.connect = (LOCAL_HUB,)
    try:
        session = open_session(cfg)
    except TransportError as err:
        print(f"d2sr replay-log: {err}", file=sys.stderr)
        return 1
    try:
        deadline = time.monotonic() + cfg.timeout
        while not alive(session, f"{keys.root}/alive/replay/*", 0.5):
            if time.monotonic() > deadline:
                print(f"d2sr replay-log: no replay of run {cfg.run!r} alive within {cfg.timeout:g} s", file=sys.stderr)
                return 1
            time.sleep(0.2)
        publishers = {}
        sent, skipped = 0, 0
        t0 = time.monotonic()
        first_ns: int | None = None
        for path in cfg.files:
            result = LoadResult(path)
            for message in read_episodes(path, result):
                try:
                    episode = parse(Episode, message.data)
                    key = keys.episodes(episode.actor_id)
                except (CodecError, ValueError):
                    skipped += 1
                    continue
                episode.ClearField("stored_phase")  # the receiving replay decides its own phase
                if not cfg.fast:
                    if cfg.rate is not None:
                        due = sent / cfg.rate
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


def replay_log_cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(ReplayLogConfig, argv, prog="d2sr replay-log", description=ReplayLogConfig.__doc__)
    setup_logging("warning")
    sys.exit(replay_log(cfg))
