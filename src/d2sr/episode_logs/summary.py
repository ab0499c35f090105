"""What episode logs hold, as `d2sr inspect` prints it: episodes, envs, actors, phases, success
rate, the replay's sample-quality indicators (episodes that moved the object, that reached the
goal) and the time span, per file."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import numpy as np

from d2sr.core.codec import CodecError, decode, parse
from d2sr.core.envs import UnknownEnvError, env_spec
from d2sr.core.episode_log import LoadResult, read_episodes
from d2sr.core.methods import phase_name
from d2sr.replay.quality import episode_quality
from d2sr.v1.episode_pb2 import Episode


def summarise(files: list[Path]) -> str:
    """The summary lines of each log in `files`, as `d2sr inspect` prints them."""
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
