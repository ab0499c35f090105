"""In-process tests of the replay's parts: storage, HER sampler, rewards on read, rate limiter,
phases, validation and the MCAP log. Service tests over Zenoh are in test_replay_service.py.

The episode factories are in support/data.py, the independent reward formulas in
support/oracles.py (the service tests use them too).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from support.data import coded_arrays, make_episode, pushed_episode, random_arrays
from support.hostile import bad_inputs
from support.oracles import check_her_batch, decode_batch, independent_reward

from d2sr.core.codec import decode as codec_decode
from d2sr.core.config import ReplayConfig
from d2sr.core.envs import env_spec
from d2sr.core.episode_log import EpisodeLog, LoadResult, free_path, read_episodes
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE, SPARSE
from d2sr.replay.ledger import OVERFLOW_ID, ActorLedger, ActorSequence
from d2sr.replay.quality import episode_quality
from d2sr.replay.rate_limiter import SampleToInsertRatio, default_error_buffer
from d2sr.replay.sampler import HerSampler
from d2sr.replay.state_machine import ReplayStateMachine, RequestError
from d2sr.replay.storage import EpisodeStorage, Shapes
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.replay_pb2 import SampleRequest, SetPhase

# -- helpers ---------------------------------------------------------------------------------


def replay_cfg(**kw: object) -> ReplayConfig:
    base = {"run": "unit", "env": "FetchPush-v4", "min_size_to_sample": 0, "rate_limit": False, "capacity": 10_000}
    return ReplayConfig.flat(**{**base, **kw})


def ingest(core: ReplayStateMachine, ep: Episode, actor: str | None = None) -> bool:
    return core.ingest(Keys(core.cfg.run).episodes(actor or ep.actor_id), ep.SerializeToString())


def batch_of(core: ReplayStateMachine, size: int) -> dict[str, np.ndarray]:
    return decode_batch(core.sample(size))


# -- storage -------------------------------------------------------------------------------


def test_storage_fifo_evicts_whole_episodes_oldest_first() -> None:
    shapes = Shapes(steps=5, obs_dim=4, goal_dim=3, act_dim=2)
    storage = EpisodeStorage(17, shapes)  # 3 slots
    assert storage.slots == 3 and storage.capacity_transitions == 15
    for i in range(5):
        obs = np.full((6, 4), i, np.float32)
        storage.add(obs, np.zeros((6, 3)), np.zeros((5, 3)), np.zeros((5, 2)), np.zeros(5), DENSE)
    assert storage.episodes == 3 and storage.transitions == 15
    assert storage.inserted_episodes == 5 and storage.evicted_episodes == 2
    kept = sorted(int(storage.observation[s, 0, 0]) for s in range(3))
    assert kept == [2, 3, 4]
    assert [int(storage.observation[s, 0, 0]) for s in range(3)] == [3, 4, 2]  # a ring: 3 and 4 overwrote 0 and 1


def test_storage_gather_reads_steps_t_and_t_plus_1_of_each_slot() -> None:
    storage = _coded_storage(4)
    ep, t = np.array([0, 3, 3, 1, 2]), np.array([0, 49, 7, 7, 30])
    tr = storage.gather(ep, t)
    np.testing.assert_array_equal(tr.observation, storage.observation[ep, t])
    np.testing.assert_array_equal(tr.action, storage.action[ep, t])
    np.testing.assert_array_equal(tr.desired_goal, storage.desired_goal[ep, t])
    np.testing.assert_array_equal(tr.next_observation, storage.observation[ep, t + 1])
    np.testing.assert_array_equal(tr.next_achieved_goal, storage.achieved_goal[ep, t + 1])
    assert tr.phase.dtype == np.uint8 and np.array_equal(tr.phase, storage.phase[ep])
    np.testing.assert_array_equal(storage.gather_achieved_goals(ep, t + 1), storage.achieved_goal[ep, t + 1])
    tr.desired_goal[:] = -9.0  # a fresh gather: writing to it leaves the storage alone
    assert (storage.desired_goal != -9.0).all()


def stored_phases(storage: EpisodeStorage) -> dict[int, int]:
    """How many stored episodes are rewarded with each phase."""
    values, counts = np.unique(storage.phase[: storage.episodes], return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True)}


def test_fetchpush_bytes_per_transition_within_15_percent_of_raw() -> None:
    storage = EpisodeStorage(1_000_000, Shapes.of_env(env_spec("FetchPush-v4")))
    raw = storage.shapes.raw_bytes_per_transition
    assert raw == 140
    assert storage.bytes_per_transition <= 1.15 * raw
    print(f"FetchPush: {storage.bytes_per_transition:.2f} bytes per stored transition (raw {raw})")


# -- sampler: HER and rewards --------------------------------------------------------------


def _coded_storage(episodes: int) -> EpisodeStorage:
    storage = EpisodeStorage(episodes * 50, Shapes.of_env(env_spec("FetchPush-v4")))
    for e in range(episodes):
        a = coded_arrays(e)
        storage.add(a["observation"], a["achieved_goal"], a["desired_goal"], a["action"], a["is_success"], DENSE)
    return storage


def test_her_future_rule_and_relabel_share() -> None:
    storage = _coded_storage(20)
    sampler = HerSampler("r3", her_k=4, seed=1)
    b = sampler.sample(storage, 20_000)
    batch = {
        "observation": b.observation,
        "action": b.action,
        "next_observation": b.next_observation,
        "goal": b.goal,
        "next_achieved_goal": b.next_achieved_goal,
        "relabeled": b.relabeled,
    }
    check_her_batch(batch, 50, 4)
    assert abs(b.relabeled.mean() - 0.8) < 0.02
    # t' is uniform over [t+1, T]: for t = 48, t' takes 49 and 50 about equally often.
    rows = b.relabeled & (b.step == 48)
    share = (b.future_step[rows] == 50).mean()
    assert 0.3 < share < 0.7
    # Every step and every episode is drawn.
    assert set(np.unique(b.step)) == set(range(50)) and len(np.unique(b.episode)) == 20


@settings(max_examples=25, deadline=None)
@given(
    steps=st.integers(1, 12),
    episodes=st.integers(1, 6),
    k=st.integers(0, 8),
    batch=st.integers(1, 300),
    seed=st.integers(0, 2**31),
)
def test_her_property_future_goal_in_same_episode(steps: int, episodes: int, k: int, batch: int, seed: int) -> None:
    storage = EpisodeStorage(steps * episodes, Shapes(steps, 3, 3, 1))
    for e in range(episodes):
        tt = np.arange(steps + 1, dtype=np.float32)
        obs = np.stack([np.full(steps + 1, e), tt, np.zeros(steps + 1)], axis=1)
        ag = np.stack([np.full(steps + 1, e), tt, np.ones(steps + 1)], axis=1)
        g = np.stack([np.full(steps, e), tt[:steps], -np.ones(steps)], axis=1)
        storage.add(obs, ag, g, tt[:steps, None], np.zeros(steps), DENSE)
    b = HerSampler("r1", her_k=k, seed=seed).sample(storage, batch)
    assert np.array_equal(b.goal[:, 0], b.observation[:, 0])  # same episode
    rel = b.relabeled
    assert np.all((b.future_step[rel] >= b.step[rel] + 1) & (b.future_step[rel] <= steps))
    assert np.array_equal(b.goal[rel, 1], b.future_step[rel].astype(np.float32))
    assert np.array_equal(b.goal[~rel, 1], b.step[~rel].astype(np.float32))
    if k == 0:
        assert not rel.any()


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "FetchReach-v4"])
@pytest.mark.parametrize("name", ["r1", "r2", "r3", "r4"])
def test_rewards_on_read_match_independent_formula(env_id: str, name: str) -> None:
    core = ReplayStateMachine(replay_cfg(env=env_id, dense_reward=name, method="d2sr"))
    rng = np.random.default_rng(3)
    for i in range(6):
        assert ingest(core, make_episode(random_arrays(rng, env_id), env_id=env_id, index=i))
    has_object = env_spec(env_id).has_object
    for phase, reward_of_phase in ((DENSE, name), (SPARSE, "sparse")):
        if phase == SPARSE:
            core.set_phase(SetPhase(phase=SPARSE, recompute=True).SerializeToString())
        b = batch_of(core, 4096)
        want = independent_reward(
            reward_of_phase, b["next_observation"][:, :3], b["next_achieved_goal"], b["goal"], has_object
        )
        np.testing.assert_allclose(b["reward"], want, rtol=1e-5, atol=1e-5)
        if phase == SPARSE:
            assert set(np.unique(b["reward"])) == {-1.0, 0.0}


PLUGIN = """
import numpy as np

def weighted(*, observation, achieved_goal, desired_goal):
    # the object's height, which no table reward reads, and the goal distance
    return observation[:, 5] - 2.0 * np.linalg.norm(achieved_goal - desired_goal, axis=-1)
"""


def test_a_plugin_dense_reward_is_what_the_replay_computes_on_read_of_relabelled_goals_too(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "replay_rewards.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    core = ReplayStateMachine(replay_cfg(dense_reward="replay_rewards:weighted", method="d2sr"))
    rng = np.random.default_rng(4)
    for i in range(6):
        assert ingest(core, make_episode(random_arrays(rng, "FetchPush-v4"), env_id="FetchPush-v4", index=i))
    b = batch_of(core, 4096)
    assert b["relabeled"].any() and not b["relabeled"].all()
    want = b["next_observation"][:, 5] - 2.0 * np.linalg.norm(b["next_achieved_goal"] - b["goal"], axis=-1)
    np.testing.assert_allclose(b["reward"], want, rtol=1e-5, atol=1e-5)
    core.set_phase(SetPhase(phase=SPARSE, recompute=True).SerializeToString())
    assert set(np.unique(batch_of(core, 512)["reward"])) <= {-1.0, 0.0}  # the switch is to the table's sparse


def test_sampler_takes_gripper_columns_and_threshold_from_the_env_facts() -> None:
    """Rewards on read use the storage's gripper columns and success distance (from the EnvSpec),
    not a fixed observation[:, 0:3] and 5 cm."""
    shapes = Shapes(steps=4, obs_dim=6, goal_dim=3, act_dim=1, gripper=(2, 5), distance_threshold=0.3)
    storage = EpisodeStorage(4 * 8, shapes)
    rng = np.random.default_rng(8)
    for _ in range(8):
        obs = rng.normal(0, 0.3, (5, 6))
        storage.add(obs, rng.normal(0, 0.3, (5, 3)), rng.normal(0, 0.3, (4, 3)), np.zeros((4, 1)), np.zeros(4), DENSE)
    b = HerSampler("r2", her_k=4, seed=2).sample(storage, 2000)
    np.testing.assert_allclose(
        b.reward, independent_reward("r2", b.next_observation[:, 2:5], b.next_achieved_goal, b.goal, True), rtol=1e-5
    )
    storage.set_all_phases(SPARSE)
    b = HerSampler("r2", her_k=4, seed=2).sample(storage, 2000)
    d2 = np.linalg.norm(b.next_achieved_goal.astype(np.float64) - b.goal, axis=-1)
    np.testing.assert_array_equal(b.reward, np.where(d2 > 0.3, -1.0, 0.0))
    assert 0.05 < (b.reward == 0).mean() < 0.95  # both outcomes occur
    assert not np.array_equal(b.reward, np.where(d2 > 0.05, -1.0, 0.0))  # 5 cm would reward otherwise


def test_reward_noise_is_fresh_uniform_and_bounded() -> None:
    core = ReplayStateMachine(replay_cfg(reward_noise=0.01, her_k=0))
    assert ingest(core, make_episode(random_arrays(np.random.default_rng(0))))
    b = batch_of(core, 5000)
    clean = independent_reward("r3", b["next_observation"][:, :3], b["next_achieved_goal"], b["goal"], True)
    noise = b["reward"] - clean
    assert np.all(np.abs(noise) <= 0.01 + 1e-5) and noise.std() > 0.004
    assert abs(noise.mean()) < 0.001


# -- phases --------------------------------------------------------------------------------


def _switch_case(recompute: bool) -> tuple[ReplayStateMachine, dict[str, np.ndarray]]:
    core = ReplayStateMachine(replay_cfg(method="d2sr" if recompute else "d2s", dense_reward="r3"))
    rng = np.random.default_rng(5)
    for i in range(4):
        ingest(core, make_episode(random_arrays(rng, marker=0.0), index=i))
    stats = core.set_phase(SetPhase(phase=SPARSE, recompute=recompute).SerializeToString())
    assert stats.phase == SPARSE and stats.phase_epoch == 1
    for i in range(4):
        ingest(core, make_episode(random_arrays(rng, marker=1.0), index=10 + i))
    return core, batch_of(core, 8192)


@pytest.mark.parametrize("recompute", [False, True])
def test_d2s_keeps_old_rewards_d2sr_recomputes(recompute: bool) -> None:
    core, b = _switch_case(recompute)
    old = b["next_observation"][:, 3] == 0.0
    args = (b["next_observation"][:, :3], b["next_achieved_goal"], b["goal"], True)
    dense, sparse = independent_reward("r3", *args), independent_reward("sparse", *args)
    want = np.where(old & (not recompute), dense, sparse)
    np.testing.assert_allclose(b["reward"], want, rtol=1e-5, atol=1e-5)
    assert 0.3 < old.mean() < 0.7
    # Each row says which reward produced it: the learner clips its target to that reward's range.
    np.testing.assert_array_equal(b["reward_phase"], np.where(old & (not recompute), DENSE, SPARSE))
    assert core.storage is not None and stored_phases(core.storage) == (
        {SPARSE: 8} if recompute else {DENSE: 4, SPARSE: 4}
    )


def test_set_phase_epoch_only_on_change_and_bad_requests() -> None:
    core = ReplayStateMachine(replay_cfg(method="d2s"))
    assert core.set_phase(SetPhase(phase=DENSE).SerializeToString()).phase_epoch == 0
    assert core.set_phase(SetPhase(phase=SPARSE).SerializeToString()).phase_epoch == 1
    assert core.set_phase(SetPhase(phase=DENSE).SerializeToString()).phase_epoch == 2
    for payload in (SetPhase(phase=0).SerializeToString(), b"\xff\xff\xff"):
        with pytest.raises(RequestError):
            core.set_phase(payload)
    fixed = ReplayStateMachine(replay_cfg(method="dense"))
    with pytest.raises(RequestError, match="refused"):
        fixed.set_phase(SetPhase(phase=SPARSE).SerializeToString())
    assert fixed.phase == DENSE and fixed.phase_epoch == 0
    assert {"phase_bad_phase", "phase_unparsable"} <= set(core.rejected)


def test_initial_phase_follows_method() -> None:
    assert ReplayStateMachine(replay_cfg(method="sparse")).phase == SPARSE
    for m in ("dense", "d2s", "d2s-recompute", "d2s-reset", "d2sr"):
        assert ReplayStateMachine(replay_cfg(method=m)).phase == DENSE


# -- rate limiter --------------------------------------------------------------------------


def test_rate_limiter_refuses_deadlocking_settings_with_numbers() -> None:
    with pytest.raises(ValueError, match=r"deadlock.*error_buffer 20.*\(40 \+ 1\)/2 = 20\.5"):
        SampleToInsertRatio(40, 1000, 20, steps=50)
    with pytest.raises(ValueError, match="updates_per_episode"):
        SampleToInsertRatio(0, 1000, None, steps=50)
    limiter = SampleToInsertRatio(40, 1000, None, steps=50)
    assert limiter.error_buffer == default_error_buffer(40) == 4 * 40 + 1
    SampleToInsertRatio(40, 1000, 20.5, steps=50)  # the bound itself
    SampleToInsertRatio(0, 0, 0, steps=50, enabled=False)


def test_core_refuses_deadlock_and_unreachable_min_size() -> None:
    with pytest.raises(ValueError, match="deadlock"):
        ReplayStateMachine(replay_cfg(rate_limit=True, updates_per_episode=10.0, error_buffer=5.0))
    with pytest.raises(ValueError, match="min_size_to_sample"):
        ReplayStateMachine(replay_cfg(min_size_to_sample=20_000, capacity=10_000))


def test_rate_limiter_blocks_and_releases_both_sides() -> None:
    # 2 updates an episode, sampling from 100 stored transitions (2 episodes of 50): offset 4.
    lim = SampleToInsertRatio(2.0, 100, 3.0, steps=50)
    assert lim.offset == 4.0 and (lim.min_diff, lim.max_diff) == (1.0, 7.0)
    assert not lim.can_sample(stored=0) and lim.can_insert(stored=0)
    lim.insert()
    lim.insert()  # 100 stored: diff 4 = offset
    assert lim.can_sample(stored=100)
    assert lim.can_insert(stored=100)  # 4 + 2 <= 7
    lim.insert()  # diff 6
    assert not lim.can_insert(stored=150) and lim.update_pause(150) and lim.paused
    assert lim.stats.insert_pauses == 1
    for _ in range(2):
        lim.sample()  # diff 4
    assert lim.can_insert(stored=150) and lim.update_pause(150) and not lim.paused
    for _ in range(3):
        lim.sample()  # diff 1
    assert not lim.can_sample(stored=150)  # 1 - 1 < 1: the learner waits


def test_the_target_is_updates_per_episode_whatever_the_batch_size() -> None:
    """The paper's 40 updates per episode hold for a learner of batch 256 and one of 2048 alike:
    the replay needs no batch size, and its stats say how many transitions that made."""
    core = ReplayStateMachine(replay_cfg(rate_limit=True, updates_per_episode=4.0, min_size_to_sample=50))
    rng = np.random.default_rng(0)
    for i in range(10):
        assert ingest(core, make_episode(random_arrays(rng), index=i))
    served = {}
    for batch_size in (256, 2048):
        before = core.limiter.sampled_batches
        while core.can_sample():
            core.sample(batch_size)
        served[batch_size] = core.limiter.sampled_batches - before
        for i in range(5):
            assert ingest(core, make_episode(random_arrays(rng), index=10 + i))
    # 10 episodes' 40 updates, less the offset of one episode's 4, plus the error buffer 4 * 4 + 1;
    # then 5 episodes' 20, at either batch size (5 more episodes follow each).
    assert served == {256: 40 - 4 + 17, 2048: 20}
    stats = core.stats()
    assert (stats.updates_per_episode, stats.sampled_batches) == (4.0, 73)
    assert stats.sampled_transitions == 53 * 256 + 20 * 2048
    # The deprecated field: the same target in transitions per transition, at the batches served.
    assert stats.samples_per_insert == pytest.approx(4.0 * (53 * 256 + 20 * 2048) / 73 / 50)
    flow = core.flow_control()
    assert (flow.inserted_episodes, flow.inserted_transitions, flow.sampled_batches) == (20, 1000, 73)


@settings(max_examples=60, deadline=None)
@given(
    upe=st.floats(0.1, 200.0),
    steps=st.integers(1, 60),
    min_size=st.integers(0, 500),
    slack=st.floats(1.0, 3.0),
    choices=st.lists(st.sampled_from(["learner", "actor", "grant"]), min_size=1, max_size=120),
    grant=st.integers(0, 40),
)
def test_rate_limiter_never_deadlocks_when_accepted(
    upe: float, steps: int, min_size: int, slack: float, choices: list[str], grant: int
) -> None:
    """Accepted settings: whichever side wants to go first, one side can always go, warm-up
    grants (a reset's, at any moment, any size) included."""
    error_buffer = slack * (upe + 1) / 2
    lim = SampleToInsertRatio(upe, min_size, error_buffer, steps=steps)
    stored = 0
    for choice in choices:
        if choice == "grant":
            lim.grant_warmup(grant)
            continue
        can_s, can_i = lim.can_sample(stored), lim.can_insert(stored)
        assert can_s or can_i, f"deadlock at diff {lim.diff}, warm-up left {lim.warmup_left}"
        if can_s and (choice == "learner" or not can_i):
            lim.sample()
        else:
            lim.insert()
            stored += steps


def test_a_warmup_grant_serves_beyond_the_ratio_with_actors_paused() -> None:
    lim = SampleToInsertRatio(2.0, 100, 3.0, steps=50)
    for _ in range(3):
        lim.insert()  # diff 6: room for no more episode (6 + 2 > 7)
    lim.grant_warmup(4)
    assert not lim.can_insert(stored=150) and lim.update_pause(150) and lim.paused
    assert [lim.sample() for _ in range(4)] == [True] * 4  # served whatever the diff: warm-up
    assert (lim.warmup_batches, lim.warmup_left, lim.sampled_batches, lim.diff) == (4, 0, 0, 6.0)
    assert lim.sample() is False and lim.can_insert(stored=150)  # at the ratio again: diff 5
    # Below the minimum size nothing can be sampled, so a grant must not stop the actors.
    empty = SampleToInsertRatio(2.0, 100, 3.0, steps=50)
    empty.grant_warmup(10)
    assert empty.can_insert(stored=50) and not empty.can_sample(stored=50)
    with pytest.raises(ValueError, match="warm-up"):
        lim.grant_warmup(-1)


def test_the_count_of_sampled_batches_follows_each_learner_start() -> None:
    """A learner killed after its checkpoint comes back with the count the checkpoint kept: the
    batches served since are given back to re-do; a request without a start changes nothing."""
    lim = SampleToInsertRatio(2.0, 100, 3.0, steps=50)
    for _ in range(4):
        lim.insert()
    assert lim.follow(11, 0, run_buffer=False) == 0 and lim.frame == 0  # a fresh run
    for _ in range(5):
        lim.sample()
    assert lim.follow(11, 3, run_buffer=False) is None and lim.sampled_batches == 5  # the same start
    assert lim.follow(0, 0, run_buffer=False) is None and lim.sampled_batches == 5  # one that does not say
    assert lim.follow(12, 2, run_buffer=False) == -3 and lim.sampled_batches == 2  # killed after update 2
    assert lim.diff == 4 * 2.0 - 2


def test_a_restarted_replay_counts_the_learners_updates_not_a_neutral_guess() -> None:
    """With the run's log reloaded, the learner's count is the debt its predecessor held; a fresh
    learner owes nothing for episodes loaded before it, nor a learner for a buffer without the log."""
    reloaded = SampleToInsertRatio(2.0, 100, 3.0, steps=50)
    reloaded.restore_neutral(10)  # (10 - 2 prefill episodes) * 2 = 16: neutral
    assert reloaded.sampled_batches == 16
    assert reloaded.follow(7, 12, run_buffer=True) == -4 and reloaded.sampled_batches == 12
    assert reloaded.follow(8, 10, run_buffer=True) == -2 and reloaded.sampled_batches == 10
    fresh_learner = SampleToInsertRatio(2.0, 100, 3.0, steps=50)
    fresh_learner.restore_neutral(10)
    assert fresh_learner.follow(7, 0, run_buffer=True) == 0 and fresh_learner.sampled_batches == 16
    no_log = SampleToInsertRatio(2.0, 100, 3.0, steps=50)
    assert no_log.follow(7, 5000, run_buffer=False) == 0 and no_log.frame == -5000
    for _ in range(3):
        no_log.sample()
    assert no_log.follow(8, 5001, run_buffer=False) == -2 and no_log.sampled_batches == 1


def test_a_replay_that_reloaded_its_log_takes_the_learners_count_from_its_request(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    first = ReplayStateMachine(replay_cfg(rate_limit=True, updates_per_episode=4.0, min_size_to_sample=50))
    first.record = EpisodeLog(tmp_path / "r.mcap", flush_interval_s=0.0)
    for i in range(6):
        assert ingest(first, make_episode(random_arrays(rng), index=i))
    first.record.close()
    core = ReplayStateMachine(replay_cfg(rate_limit=True, updates_per_episode=4.0, min_size_to_sample=50))
    core.load((tmp_path / "r.mcap",))
    assert core.logged_episodes == 6 and core.limiter.sampled_batches == 20  # neutral: (6 - 1) * 4
    ask = core.parse_sample_request(SampleRequest(batch_size=8, ratio_updates=9, learner_start=5).SerializeToString())
    assert ask == (8, 5, True) and core.stats().ratio_batches == 9
    again = core.parse_sample_request(SampleRequest(batch_size=8, ratio_updates=9, learner_start=5).SerializeToString())
    assert not again.new_start and core.stats().ratio_batches == 9
    while core.can_sample():
        core.sample(8)
    # 24 episodes' worth less the 9 trained, less the offset's 4, plus the error buffer's 17
    assert core.stats().ratio_batches == 9 + (24 - 9 - 4 + 17)


def test_sample_quality_indicators_on_hand_made_episodes() -> None:
    spec = env_spec("FetchPush-v4")
    still = pushed_episode((1.3, 0.7, 0.42), (1.3, 0.7, 0.42), (1.4, 0.8, 0.42))
    pushed = pushed_episode((1.3, 0.7, 0.42), (1.36, 0.7, 0.42), (1.4, 0.8, 0.42))  # 6 cm: more than 5
    nudged = pushed_episode((1.3, 0.7, 0.42), (1.34, 0.7, 0.42), (1.4, 0.8, 0.42))  # 4 cm: not moved
    delivered = pushed_episode((1.3, 0.7, 0.42), (1.4, 0.79, 0.42), (1.4, 0.8, 0.42))
    at_goal = pushed_episode((1.4, 0.8, 0.42), (1.4, 0.8, 0.42), (1.4, 0.8, 0.42))  # reached without moving
    expected = {"still": (False, False), "pushed": (True, False), "nudged": (False, False),
                "delivered": (True, True), "at_goal": (False, True)}  # fmt: skip
    episodes = {"still": still, "pushed": pushed, "nudged": nudged, "delivered": delivered, "at_goal": at_goal}
    for name, ep in episodes.items():
        ag, success = codec_decode(ep.achieved_goal, "ag"), codec_decode(ep.is_success, "success")
        quality = episode_quality(ag, success, spec)
        assert (quality.moved, quality.reached) == expected[name], name
    # Counted by the phase they were inserted in, loaded ones too, and published per phase.
    core = ReplayStateMachine(replay_cfg(method="d2sr"))
    for i, ep in enumerate(episodes.values()):
        ep.episode_index = i
        assert ingest(core, ep)
    core.set_phase(SetPhase(phase=SPARSE, recompute=True).SerializeToString())
    delivered.episode_index = 5
    assert ingest(core, delivered)
    by_phase = {q.phase: (q.episodes, q.moved, q.reached) for q in core.stats().quality}
    assert by_phase == {DENSE: (5, 2, 2), SPARSE: (1, 1, 1)}  # recompute relabels rewards, not these counts
    assert [q.phase for q in core.sample(8).quality] == [DENSE, SPARSE]


def test_fetch_reach_has_no_moved_indicator() -> None:
    core = ReplayStateMachine(replay_cfg(env="FetchReach-v4"))
    rng = np.random.default_rng(4)
    assert ingest(core, make_episode(random_arrays(rng, "FetchReach-v4"), env_id="FetchReach-v4"))
    (quality,) = core.stats().quality
    assert quality.episodes == 1 and not quality.HasField("moved")


# -- validation ----------------------------------------------------------------------------


def test_every_bad_input_is_rejected_by_reason_and_touches_nothing() -> None:
    core = ReplayStateMachine(replay_cfg(max_payload_bytes=200_000))
    rng = np.random.default_rng(1)
    assert ingest(core, make_episode(random_arrays(rng)))
    before = [a.copy() for a in (core.storage.records, core.storage.success, core.storage.phase)]
    expected: dict[str, int] = {}
    for reason, actor, payload in bad_inputs():
        assert not core.ingest(core.keys.episodes(actor), payload), reason
        expected[reason] = expected.get(reason, 0) + 1
    assert not core.ingest("d2sr/other/episodes/a-0", make_episode(random_arrays(rng)).SerializeToString())
    expected["bad_key"] = 1
    assert dict(core.rejected) == expected
    after = (core.storage.records, core.storage.success, core.storage.phase)
    assert all(np.array_equal(b, a) for b, a in zip(before, after, strict=True))
    assert core.storage.episodes == 1
    for payload in (b"\xff\xff", SampleRequest(batch_size=0).SerializeToString()):
        with pytest.raises(RequestError):
            core.parse_sample_request(payload)
    with pytest.raises(RequestError, match="bad_batch_size"):
        core.parse_sample_request(SampleRequest(batch_size=core.cfg.max_batch_size + 1).SerializeToString())
    assert core.rejected["sample_bad_batch_size"] == 2 and core.rejected["sample_unparsable"] == 1


def test_env_and_shapes_from_the_first_valid_episode() -> None:
    core = ReplayStateMachine(replay_cfg(env=None))
    assert core.storage is None and core.stats().env_id == ""
    rng = np.random.default_rng(2)
    assert ingest(core, make_episode(random_arrays(rng, "FetchReach-v4"), env_id="FetchReach-v4"))
    assert core.stats().env_id == "FetchReach-v4" and core.storage.shapes.obs_dim == 10
    assert not ingest(core, make_episode(random_arrays(rng)))
    assert core.rejected == {"wrong_env": 1}


# -- per-actor counts: loss made visible -----------------------------------------------------


def _ledger_of(*episodes: tuple[int, int]) -> ActorSequence:
    """The counts of one actor after (restarts, episode_index) pairs arrived in this order."""
    ledger = ActorLedger()
    for restarts, index in episodes:
        ledger.count("a-0", restarts, index)
    return ledger.actors["a-0"]


def test_ledger_in_order_across_worker_restarts_has_no_gaps() -> None:
    seq = _ledger_of((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (3, 0))  # incarnation 2 sent nothing
    assert seq == ActorSequence(episodes=6, gaps=0, restarts=3, next_index=1)


def test_ledger_counts_skipped_indices_as_gaps() -> None:
    assert _ledger_of((0, 0), (0, 3), (0, 4)).gaps == 2  # 1 and 2 never arrived
    # A new incarnation whose first episodes are missing: its indices before the first received.
    assert _ledger_of((0, 0), (1, 2)).gaps == 2
    # The first episode the replay hears of is the baseline (say the replay itself restarted).
    assert _ledger_of((2, 7), (2, 8)) == ActorSequence(episodes=2, gaps=0, restarts=2, next_index=9)


def test_ledger_repeated_reordered_and_restarted_sequences() -> None:
    # A repeat or a late episode: out of order, never a gap, the newest stays where it was.
    seq = _ledger_of((0, 0), (0, 1), (0, 2), (0, 1), (0, 3))
    assert (seq.gaps, seq.out_of_order, seq.next_index, seq.episodes) == (0, 1, 4, 5)
    # A late episode that fills a gap leaves the gap counted (no per-index memory).
    seq = _ledger_of((0, 0), (0, 2), (0, 1))
    assert (seq.gaps, seq.out_of_order) == (1, 1)
    # An older incarnation arriving late: out of order too.
    assert _ledger_of((1, 0), (1, 1), (0, 5)).out_of_order == 1
    # Index 0 behind the newest: the actor process restarted and counts from (0, 0) again.
    seq = _ledger_of((0, 0), (0, 1), (2, 0), (2, 1), (0, 0), (0, 1))
    assert (seq.gaps, seq.sequence_restarts, seq.out_of_order, seq.restarts, seq.next_index) == (0, 1, 0, 0, 2)


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(0, 12), min_size=1, max_size=5),
    drops=st.lists(st.booleans(), min_size=60, max_size=60),
)
def test_ledger_gaps_are_the_dropped_episodes_it_can_see(lengths: list[int], drops: list[bool]) -> None:
    """Incarnations of `lengths` episodes, some dropped in transport: the gaps are the drops after
    the first received episode that some later episode of the same incarnation reveals."""
    sent = [(r, i) for r, n in enumerate(lengths) for i in range(n)]
    delivered = [e for e, drop in zip(sent, drops, strict=False) if not drop] + sent[len(drops) :]
    if not delivered:
        return
    first = delivered[0]
    expected = 0
    for r in range(len(lengths)):
        mine = [i for rr, i in delivered if rr == r]
        if mine:
            start = first[1] if r == first[0] else 0
            expected += sum(1 for i in range(start, max(mine)) if (r, i) not in delivered)
    seq = _ledger_of(*delivered)
    assert seq.gaps == expected and seq.episodes == len(delivered) and seq.out_of_order == 0


def test_ledger_tracks_a_bounded_number_of_actor_ids() -> None:
    ledger = ActorLedger(max_actors=2)
    for actor in ("a", "b", "c", "d", "a"):
        ledger.count(actor, 0, 5)
    assert set(ledger.actors) == {"a", "b", OVERFLOW_ID}
    assert ledger.actors[OVERFLOW_ID].episodes == 2 and ledger.actors["a"].out_of_order == 1


def test_core_counts_wire_episodes_per_actor_not_logged_ones(tmp_path: Path) -> None:
    core = ReplayStateMachine(replay_cfg())
    rng = np.random.default_rng(12)
    for actor, restarts, index in (("a-0", 0, 0), ("a-0", 0, 1), ("a-1", 0, 0), ("a-0", 1, 0), ("a-1", 0, 3)):
        assert ingest(core, make_episode(random_arrays(rng), actor_id=actor, index=index, restarts=restarts))
    # Delivered but rejected afterwards: received (the transport did its part), counted by reason too.
    bad = make_episode(random_arrays(rng, "FetchReach-v4"), env_id="FetchReach-v4", actor_id="a-1", index=4)
    assert not ingest(core, bad) and core.rejected["wrong_env"] == 1
    # Not attributable to an actor: counted as rejected only.
    assert not core.ingest(
        core.keys.episodes("a-2"), make_episode(random_arrays(rng), actor_id="a-0").SerializeToString()
    )
    assert not core.ingest(core.keys.episodes("a-2"), b"junk")
    stats = core.stats()
    assert set(stats.actors) == {"a-0", "a-1"}
    a0, a1 = stats.actors["a-0"], stats.actors["a-1"]
    assert (a0.episodes, a0.gaps, a0.restarts, a0.next_index) == (3, 0, 1, 1)
    assert (a1.episodes, a1.gaps, a1.restarts, a1.next_index) == (3, 2, 0, 5)
    # Logged episodes (--load) are not received on the wire: no counts.
    log = EpisodeLog(tmp_path / "l.mcap", flush_interval_s=0.0)
    for i in (0, 5):
        ep = make_episode(random_arrays(rng), actor_id="a-9", index=i)
        ep.stored_phase = DENSE
        log.write(core.keys.episodes("a-9"), ep)
    log.close()
    loaded = ReplayStateMachine(replay_cfg())
    loaded.load((tmp_path / "l.mcap",))
    assert loaded.storage is not None and loaded.storage.episodes == 2 and len(loaded.stats().actors) == 0


# -- MCAP log ------------------------------------------------------------------------------


def test_mcap_log_round_trip_truncation_and_no_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    rng = np.random.default_rng(4)
    keys = Keys("unit")
    log = EpisodeLog(path, flush_interval_s=0.0)
    sent = []
    for i in range(30):
        ep = make_episode(random_arrays(rng), actor_id=f"a-{i % 2}", index=i)
        ep.stored_phase = DENSE if i < 20 else SPARSE
        log.write(keys.episodes(ep.actor_id), ep)
        sent.append(ep)
    log.flush()
    size_flushed = path.stat().st_size
    # As after kill -9: no footer, and a partly written record at the end.
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:size_flushed] + data[size_flushed - 500 : size_flushed - 100])
    result = LoadResult(cut)
    got = [Episode.FromString(d) for _, d, _ in read_episodes(cut, result)]
    assert [e.episode_index for e in got] == list(range(30)) and result.truncated
    log.close()
    complete = LoadResult(path)
    assert len(list(read_episodes(path, complete))) == 30 and complete.truncated is None
    assert free_path(path) == tmp_path / "ep-1.mcap"
    second = EpisodeLog(path)
    assert second.path == tmp_path / "ep-1.mcap"
    second.close()
    assert len(list(read_episodes(path))) == 30  # the first log is intact
    # Readable by generic tools from the schema embedded in the file (as Foxglove does).
    with open(path, "rb") as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert [(c.topic, s.name, m.episode_index) for s, c, _, m in decoded][:2] == [
        (keys.episodes("a-0"), "d2sr.v1.Episode", 0),
        (keys.episodes("a-1"), "d2sr.v1.Episode", 1),
    ]
    assert decoded[25][3].stored_phase == SPARSE and list(decoded[0][3].observation.shape) == [51, 25]
    # A replay loads it with the recorded phases.
    core = ReplayStateMachine(
        replay_cfg(method="d2s", rate_limit=True, updates_per_episode=2.0, min_size_to_sample=500)
    )
    core.load((cut,))
    assert core.storage.episodes == 30 and stored_phases(core.storage) == {DENSE: 20, SPARSE: 10}
    # The limiter restarts at its neutral point: both sides may go, neither floods.
    assert (
        core.limiter.diff == 2.0 * 500 / 50 and core.can_sample() and core.limiter.can_insert(core.stored_transitions)
    )
    assert core.stats().inserted_episodes == 30 and core.stats().sampled_transitions == 0


def test_core_records_accepted_episodes_only(tmp_path: Path) -> None:
    core = ReplayStateMachine(replay_cfg())
    core.record = EpisodeLog(tmp_path / "r.mcap", flush_interval_s=0.0)
    rng = np.random.default_rng(6)
    ingest(core, make_episode(random_arrays(rng), index=1))
    core.ingest(core.keys.episodes("a-0"), b"junk")
    core.set_phase(SetPhase(phase=SPARSE).SerializeToString())
    ingest(core, make_episode(random_arrays(rng), index=2))
    core.record.close()
    logged = [(t, Episode.FromString(d)) for t, d, _ in read_episodes(tmp_path / "r.mcap")]
    assert [(t, e.episode_index, e.stored_phase) for t, e in logged] == [
        (core.keys.episodes("a-0"), 1, DENSE),
        (core.keys.episodes("a-0"), 2, SPARSE),
    ]
