"""A run's policy exported and checked: written in a format (`d2sr.export.formats`), then run
on recorded observations (the run's episode log, else fresh env steps) against the PyTorch
policy; a file that differs by more than TOLERANCE is removed."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from d2sr.core.envs import ENVS, EnvSpec
from d2sr.export.formats import SUFFIXES, runner, write

TOLERANCE = 1e-4
"""Largest difference from the PyTorch policy an export may have (float32 rounding is ~1e-7)."""


def recorded_inputs(run_dir: Path | None, spec: EnvSpec, limit: int = 2000) -> tuple[np.ndarray, np.ndarray, str]:
    """Observations and goals to check an export on: the run's episode log, else a few fresh
    episodes of random actions; and where they came from."""
    from d2sr.core import codec
    from d2sr.core.episode_log import read_episodes
    from d2sr.v1.episode_pb2 import Episode

    observations, goals = [], []
    for log_path in sorted(run_dir.glob("episodes*.mcap")) if run_dir is not None else []:
        for message in read_episodes(log_path):
            try:
                episode = codec.parse(Episode, message.data)
                obs = codec.decode(episode.observation, "observation", dtype=np.float32)
                goal = codec.decode(episode.desired_goal, "desired_goal", dtype=np.float32)
            except codec.CodecError:
                continue
            observations.append(obs[: len(goal)])
            goals.append(goal)
            if sum(len(g) for g in goals) >= limit:
                return np.concatenate(observations)[:limit], np.concatenate(goals)[:limit], f"{run_dir} episode log"
    if observations:
        return np.concatenate(observations), np.concatenate(goals), f"{run_dir} episode log"
    from d2sr.evaluation.rendering import make_env

    env = make_env(spec, video=False)
    rng = np.random.default_rng(0)
    for episode in range(4):
        obs, _ = env.reset(seed=episode)
        for _ in range(spec.episode_steps):
            observations.append(obs["observation"])
            goals.append(obs["desired_goal"])
            obs, *_ = env.step(rng.uniform(-1, 1, spec.act_dim))
    env.close()
    return np.asarray(observations, np.float32), np.asarray(goals, np.float32), "4 fresh episodes of random actions"


def default_out(source: Path, fmt: str) -> Path:
    """Where an export goes unless told: policy.onnx or policy.ts.pt in the run directory, else
    beside the policy file."""
    folder = source if source.is_dir() else source.parent
    return folder / f"policy{SUFFIXES[fmt]}"


def export(source: Path, fmt: str, out: Path | None = None) -> int:
    """Export the policy of `source` (a run directory, checkpoint.pt or policy.pt) as `fmt` into
    `out` (default: `default_out`), checked; the exit status of `d2sr export` (0, 1 when the file
    differs, 2 when there is no policy to export), its messages printed."""
    from d2sr.api import PolicyError, load_policy

    try:
        policy = load_policy(source)
    except PolicyError as err:
        print(f"d2sr export: error: {err}", file=sys.stderr)
        return 2
    out = out if out is not None else default_out(source, fmt)
    out.parent.mkdir(parents=True, exist_ok=True)
    write(policy.shipped, fmt, out)
    act, _ = runner(out)
    spec = ENVS[policy.env_id]
    observations, goals, where = recorded_inputs(policy.run_dir, spec)
    exported = act(observations, goals)
    expected, _ = policy.predict({"observation": observations, "desired_goal": goals})
    diff = float(np.max(np.abs(exported - expected)))
    if not diff <= TOLERANCE:
        out.unlink()
        print(
            f"d2sr export: error: the {fmt} file differs from the policy by {diff:.3g} (> {TOLERANCE:g}); not written",
            file=sys.stderr,
        )
        return 1
    print(
        f"wrote {out}: {policy.method} on {policy.env_id}, epoch {policy.epoch}; max |action difference| {diff:.2e} over {len(goals):,} observations ({where})"
    )
    return 0
