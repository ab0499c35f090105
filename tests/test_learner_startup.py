"""Unit tests of the learner's start-up (services/learner/startup.py): checkpoints of another
method, env or shape refused, and a checkpoint from before the warm-up ledger resumed."""

from __future__ import annotations

from pathlib import Path

import pytest

from d2sr.core.config import LearnerConfig, to_dict
from d2sr.core.envs import env_spec
from d2sr.core.methods import DENSE, SPARSE, method
from d2sr.core.normalizer import Normalizer
from d2sr.learner import resume_state, startup
from d2sr.learner.progress import Progress
from d2sr.learner.startup import RefusalError, check_checkpoint
from d2sr.learner.td3 import TD3, TD3Params
from d2sr.learner.warmup import WarmupLedger
from d2sr.v1.replay_pb2 import ReplayStats


def test_a_checkpoint_of_another_method_env_or_shape_is_refused(tmp_path: Path) -> None:
    saved = {"config": to_dict(LearnerConfig.flat(env="FetchReach-v4", method="d2sr", hidden_sizes=(64, 64)))}
    check_checkpoint(LearnerConfig.flat(env="FetchReach-v4", method="d2sr", hidden_sizes=(64, 64)), saved, tmp_path)
    for other in (
        LearnerConfig.flat(env="FetchPush-v4", method="d2sr", hidden_sizes=(64, 64)),
        LearnerConfig.flat(env="FetchReach-v4", method="d2s", hidden_sizes=(64, 64)),
        LearnerConfig.flat(env="FetchReach-v4", method="d2sr", hidden_sizes=(64, 64, 64)),
    ):
        with pytest.raises(RefusalError, match="checkpoint"):
            check_checkpoint(other, saved, tmp_path)
    # A branch may change the method, but only from a prefix still in its dense phase.
    prefix = {**saved, "progress": {"phase": DENSE, "switched": False}}
    check_checkpoint(
        LearnerConfig.flat(env="FetchReach-v4", method="d2s", hidden_sizes=(64, 64)), prefix, tmp_path, branch=True
    )
    for cfg, state, why in (
        (
            LearnerConfig.flat(env="FetchReach-v4", method="d2s", hidden_sizes=(64, 64)),
            {**prefix, "progress": {"phase": SPARSE, "switched": True}},
            "switched already",
        ),
        (LearnerConfig.flat(env="FetchReach-v4", method="sparse", hidden_sizes=(64, 64)), prefix, "does not start"),
        (
            LearnerConfig.flat(env="FetchReach-v4", method="d2s", dense_reward="r2", hidden_sizes=(64, 64)),
            prefix,
            "dense_reward",
        ),
    ):
        with pytest.raises(RefusalError, match=why):
            check_checkpoint(cfg, state, tmp_path, branch=True)


TODAYS_PROGRESS = {
    "phase": SPARSE, "epoch": 12, "updates": 4800, "episodes": 130, "prefill_episodes": 2, "env_steps": 6500,
    "weights_version": 250, "switched": True, "resets": 1, "switch_updates": 3900, "wall_time_s": 321.5,
    "last_test_success": 0.4, "success_history": [0.0, 0.1], "distance_history": [0.2, 0.1], "segment_start": 10,
    "warmup_updates": 700, "warmup_owed": 300, "warmup_grant": 1, "warmup_lost": 2, "fired": "",
    "moved_at_epoch": 0, "reached_at_epoch": 14,
}  # fmt: skip
"""`Progress.state_dict()` as the learner wrote it before the warm-up ledger had a state of its own."""


def test_a_checkpoint_from_before_the_ledger_resumes_with_its_warmup_debt(tmp_path: Path) -> None:
    """A run checkpointed in the middle of a warm-up by the learner of before the split resumes
    with the rest owed, its grant's number and its losses, and every other counter as it was."""
    cfg = LearnerConfig(env="FetchReach-v4", hidden_sizes=(16, 16), out_dir=tmp_path)
    spec = env_spec(cfg.env)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, cfg.hidden_sizes, TD3Params.of(cfg))
    state = {
        "td3": td3.state_dict(),
        "obs_norm": Normalizer(spec.obs_dim).state_dict(),
        "goal_norm": Normalizer(spec.goal_dim).state_dict(),
        "progress": dict(TODAYS_PROGRESS),
        "rng": resume_state.rng_state("cpu"),
    }
    progress, ledger, *_ = startup.build(cfg, spec, method("d2sr"), ReplayStats(), state)
    assert ledger == WarmupLedger(updates=700, owed=300, grant=1, lost=2)
    # The replay's totals seen are the start's to catch up with (none in a checkpoint this old).
    kept = {k: v for k, v in TODAYS_PROGRESS.items() if not k.startswith("warmup_")}
    kept |= {"replay_episodes_seen": None, "replay_transitions_seen": None}
    assert progress.state_dict() == kept
    # Written again, it keeps its ledger apart; a checkpoint from before grants were numbered has none.
    assert WarmupLedger.from_checkpoint({"progress": progress.state_dict(), "warmup": ledger.state_dict()}) == ledger
    older = {k: v for k, v in TODAYS_PROGRESS.items() if k not in ("warmup_grant", "warmup_lost")}
    assert WarmupLedger.from_checkpoint({"progress": older}) == WarmupLedger(updates=700, owed=300)
    assert Progress.from_state(older).state_dict() == kept
