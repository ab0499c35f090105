"""An evaluation's episodes and result: episode seeds from a stream of their own, each episode
played through the one episode loop (`d2sr.core.rollout`), the counts with their Wilson
interval as evaluation.json holds them, the summary line, and the files an evaluation writes."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from d2sr.core import run_dir as run_files
from d2sr.core import tracking
from d2sr.core.rollout import collect_episode
from d2sr.core.run_dir import CONFIG_FILE, EVALUATION_FILE, POLICY_FILE
from d2sr.evaluation.config import BASELINES, EvaluateConfig
from d2sr.evaluation.policies import LoadedPolicy, actor_of
from d2sr.evaluation.rendering import FrameRecorder, write_video

log = logging.getLogger("d2sr.evaluate")


Z95 = 1.959963984540054


SEED_STREAM = 0x6576616C
"""Mixed into the SeedSequence ("eval" in ASCII) so this stream is not the one any service spawns."""


SEED_BASE = 2**31
"""Workers draw every training and test episode seed from [0, 2**31); ours lie in [2**31, 2**32)."""


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (sensible at 0 and n successes)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def episode_seeds(seed: int, n: int) -> list[int]:
    """`n` distinct env seeds in [2**31, 2**32), from a stream of their own. Drawn one by one,
    so the first k of them do not depend on n: more episodes extend an evaluation."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, SEED_STREAM]))
    seeds: dict[int, None] = {}  # insertion-ordered set
    while len(seeds) < n:
        seeds.setdefault(SEED_BASE + int(rng.integers(SEED_BASE)), None)
    return list(seeds)


def evaluate_policy(cfg: EvaluateConfig, loaded: LoadedPolicy, env: gym.Env) -> dict[str, Any]:
    """Run the episodes; the result as the JSON object written to evaluation.json."""
    video_episodes = min(cfg.video_episodes, cfg.episodes) if cfg.video is not None else 0
    successes, distances = 0, []
    for i, seed in enumerate(episode_seeds(cfg.seed, cfg.episodes)):
        if isinstance(env, FrameRecorder):
            env.recording = i < video_episodes
        act = actor_of(loaded, seed)
        arrays = collect_episode(env, loaded.spec, act, seed=seed, obs_noise=loaded.obs_noise)
        assert arrays is not None  # no should_stop: an episode always completes
        successes += arrays.success
        distances.append(arrays.final_distance)
        log.info(
            "episode %d/%d (seed %d): success %d, final distance %.3f",
            i + 1,
            cfg.episodes,
            seed,
            arrays.success,
            arrays.final_distance,
        )
    if isinstance(env, FrameRecorder) and cfg.video is not None:
        write_video(cfg.video, env.frames)
        log.info("wrote %s: %d frames of %d episodes", cfg.video, len(env.frames), video_episodes)
    low, high = wilson_interval(successes, cfg.episodes)
    return {
        "episodes": cfg.episodes,
        "successes": successes,
        "success_rate": successes / cfg.episodes,
        "ci95": [low, high],
        "mean_final_distance": float(np.mean(distances)),
        "env_id": loaded.spec.env_id,
        "policy": loaded.source,
        "method": loaded.method,
        "epoch": loaded.epoch,
        "env_steps": loaded.env_steps,
        "evaluation_seed": cfg.seed,  # of these episodes, not of the run's training
        "run_seed": _run_seed(loaded.run_dir),
        "obs_noise": loaded.obs_noise,
    }


def _run_seed(run_dir: Path | None) -> int | None:
    """The seed the run trained with (its config.yaml), if there is one to read."""
    if run_dir is None or not (run_dir / CONFIG_FILE).is_file():
        return None
    seed = (run_files.read_config(run_dir).get("train") or {}).get("seed")
    return seed if isinstance(seed, int) else None


def summary(result: dict[str, Any]) -> str:
    low, high = result["ci95"]
    if result["policy"] in BASELINES:
        who = f"{result['env_id']} {result['policy']} policy"
    else:
        who = f"{result['env_id']} {result['method']}, epoch {result['epoch']} ({result['env_steps']:,} env steps)"
        who += f", {POLICY_FILE}" if result["policy"] == "shipped" else ""
    return (
        f"{who}: "
        f"success {result['success_rate']:.3f} ({result['successes']}/{result['episodes']}), "
        f"95% CI [{low:.3f}, {high:.3f}]; mean final distance {result['mean_final_distance']:.4f}"
    )


def write_results(cfg: EvaluateConfig, loaded: LoadedPolicy, result: dict[str, Any]) -> list[str]:
    """The evaluation's files: its JSON (where `cfg.result_path` says; a run trained with --track
    gets it too), with --ship the policy just evaluated as RUN_DIR/policy.pt, and the video
    `evaluate_policy` wrote; the paths written, in that order."""
    result_path = cfg.result_path
    written = [str(p) for p in (result_path, cfg.video) if p is not None]
    if result_path is not None:
        run_files.write_json(result_path, result)
        if loaded.run_dir is not None and result_path == loaded.run_dir / EVALUATION_FILE:
            tracking.track_evaluation(loaded.run_dir)  # a run trained with --track gets it too
    if cfg.ship:
        assert loaded.run_dir is not None and loaded.shipped is not None
        from d2sr.core.shipped_policy import write_policy

        write_policy(loaded.run_dir / POLICY_FILE, loaded.shipped)  # the weights just evaluated
        written.insert(1, str(loaded.run_dir / POLICY_FILE))
    return written
