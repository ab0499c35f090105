"""The replay's state machine, free of any transport: validation, storage, sampling, phases,
rate limiting, the MCAP log and the statistics. The server (server.py) drives it from one
thread, so every operation here is atomic with respect to the others."""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, TypeVar

import numpy as np

from d2sr.core.codec import CodecError, decode, encode, parse
from d2sr.core.config import MAX_WARMUP_UPDATES, ReplayConfig
from d2sr.core.envs import ENVS, EnvSpec, UnknownEnvError, env_spec
from d2sr.core.episode_log import EpisodeLog, LoadResult, read_episodes
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE, SPARSE, method, phase_name
from d2sr.core.python_logging import RateLimitedLogger
from d2sr.core.seeding import Purpose, stream
from d2sr.replay.ledger import ActorLedger
from d2sr.replay.quality import QualityCounts, episode_quality
from d2sr.replay.rate_limiter import SampleToInsertRatio
from d2sr.replay.sampler import HerSampler
from d2sr.replay.storage import EpisodeStorage, Shapes
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.replay_pb2 import FlowControl, ReplayStats, SampleBatch, SampleRequest, SetPhase, Warmup

log = logging.getLogger("d2sr.replay")

MAX_REQUEST_BYTES = 4096
R = TypeVar("R", SampleRequest, SetPhase, Warmup)
"""Sample and phase requests are a few bytes; anything larger is hostile."""


class SampleAsk(NamedTuple):
    """A sample request, checked: the batch size and the learner start that sent it."""

    batch_size: int
    learner_start: int
    """SampleRequest.learner_start (0: a learner that does not say)."""
    new_start: bool
    """The first request of that start: the rate limiter follows it from now on."""


class RequestError(ValueError):
    """A request answered with an error reply "<reason>: <details>"."""

    def __init__(self, reason: str, details: str) -> None:
        super().__init__(f"{reason}: {details}")
        self.reason = reason


@dataclass(frozen=True)
class DecodedEpisode:
    """A wire episode's arrays, decoded and checked against the run's shapes (`decode_episode`):
    what the replay stores."""

    observation: np.ndarray
    achieved_goal: np.ndarray
    desired_goal: np.ndarray
    action: np.ndarray
    success: np.ndarray


def decode_episode(episode: Episode, shapes: Shapes) -> DecodedEpisode:
    """The arrays of `episode`, checked against the run's shapes; CodecError otherwise."""
    t = shapes.steps
    f32 = np.float32
    obs = decode(episode.observation, "observation", dtype=f32, shape=(t + 1, shapes.obs_dim), finite=True)
    ag = decode(episode.achieved_goal, "achieved_goal", dtype=f32, shape=(t + 1, shapes.goal_dim), finite=True)
    goal = decode(episode.desired_goal, "desired_goal", dtype=f32, shape=(t, shapes.goal_dim), finite=True)
    action = decode(episode.action, "action", dtype=f32, shape=(t, shapes.act_dim), finite=True)
    success = decode(episode.is_success, "is_success", dtype=f32, shape=(t,), finite=True)
    if not np.isin(success, (0.0, 1.0)).all():
        raise CodecError("is_success", "values other than 0 and 1", "bad_value")
    return DecodedEpisode(obs, ag, goal, action, success.astype(np.uint8))


class ReplayStateMachine:
    """Everything the replay knows. Not thread-safe: one thread drives it."""

    def __init__(self, cfg: ReplayConfig) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.run)
        self.method = method(cfg.rewards.method)
        self.phase = int(self.method.initial_phase)
        self.phase_epoch = 0
        # Its own stream for each start of the run (d2sr.core.seeding), not cfg.seed again.
        streams = stream(
            Purpose.HER_SAMPLER, seed=cfg.seed, start=cfg.streams.start, seed_stream=cfg.streams.seed_stream
        )
        self.sampler = HerSampler(cfg.rewards.dense_reward, cfg.her_k, cfg.reward_noise, streams)
        # Every Fetch task has episodes of the same length; before the env is known, size
        # with the longest (the limiter learns the env's T with the storage).
        steps = env_spec(cfg.env).episode_steps if cfg.env else max(s.episode_steps for s in ENVS.values())
        self.limiter = SampleToInsertRatio(
            cfg.rate.updates_per_episode, cfg.min_size_to_sample, cfg.error_buffer, steps=steps, enabled=cfg.rate_limit
        )
        slots = cfg.capacity // steps
        if slots < 1:
            raise ValueError(f"capacity {cfg.capacity} holds no episode of {steps} steps")
        if cfg.min_size_to_sample > slots * steps:
            raise ValueError(
                f"min_size_to_sample {cfg.min_size_to_sample} exceeds the capacity of {slots * steps} "
                "stored transitions: sampling could never start"
            )
        self.quality = QualityCounts()
        """Sample-quality indicators of the inserted episodes, per phase (quality.py)."""
        self.spec: EnvSpec | None = None
        self.storage: EpisodeStorage | None = None
        if cfg.env:
            self._set_env(env_spec(cfg.env))
        self.rejected: Counter[str] = Counter()
        self.ledger = ActorLedger()
        """Wire episodes and gaps per actor: a lost episode shows in the stats, not only as a shortfall."""
        self.sample_requests = 0
        self.sampled_batches = 0
        """Batches served since this replay started (the limiter's count also holds the ones a
        --load restores as if sampled)."""
        self.sampled_transitions = 0
        self.logged_episodes = 0
        """Episodes stored from the run's logs at start (`load`): the buffer continues the run."""
        self.started = time.monotonic()
        self.bad_input = RateLimitedLogger(log)
        self.record: EpisodeLog | None = None

    # -- episodes ------------------------------------------------------------------------

    def _set_env(self, spec: EnvSpec) -> None:
        self.spec = spec
        shapes = Shapes.of_env(spec)
        self.storage = EpisodeStorage(self.cfg.capacity, shapes)
        self.limiter.steps = shapes.steps
        self.quality.has_object = spec.has_object
        log.info(
            "storage for %s: %d episodes of %d steps (%d transitions), %.1f MB, %.1f bytes/transition (raw %d)",
            spec.env_id,
            self.storage.slots,
            shapes.steps,
            self.storage.capacity_transitions,
            self.storage.nbytes / 1e6,
            self.storage.bytes_per_transition,
            shapes.raw_bytes_per_transition,
        )

    def reject(self, reason: str, message: str, *args: object) -> None:
        self.rejected[reason] += 1
        self.bad_input.warning(reason, f"rejected ({reason}): {message}", *args)

    def ingest(self, key: str, payload: bytes, *, stored_phase: int | None = None, source: str = "wire") -> bool:
        """Validate and store one episode; False (and counted by reason) if rejected.

        Wire episodes are stored with the replay's phase; logged ones (`stored_phase`) keep theirs.
        """
        try:
            episode = parse(Episode, payload, max_bytes=self.cfg.max_payload_bytes)
        except CodecError as err:
            self.reject(err.reason, "%s episode on %s: %s", source, key, err)
            return False
        key_actor = self.keys.actor_id_of(key)
        if key_actor is None:
            self.reject("bad_key", "%s episode on key %s outside %s", source, key, self.keys.all_episodes)
            return False
        if episode.actor_id != key_actor:
            self.reject("actor_mismatch", "episode of actor %r on the key of %r", episode.actor_id, key_actor)
            return False
        if source == "wire":  # delivered, whatever validation says next; logged episodes were counted live
            self._count_received(key_actor, int(episode.restarts), int(episode.episode_index))
        try:
            spec = env_spec(episode.env_id)
        except UnknownEnvError as err:
            self.reject("unknown_env", "from %s: %s", key_actor, err)
            return False
        if self.spec is not None and spec.env_id != self.spec.env_id:
            self.reject("wrong_env", "from %s: env %s, this run is %s", key_actor, spec.env_id, self.spec.env_id)
            return False
        try:
            arrays = decode_episode(episode, Shapes.of_env(spec))
        except CodecError as err:
            self.reject(err.reason, "from %s: %s", key_actor, err)
            return False
        phase = self.phase if stored_phase is None else stored_phase
        if phase not in (DENSE, SPARSE):
            self.reject("bad_phase", "%s episode from %s: stored phase %s", source, key_actor, phase)
            return False
        if self.spec is None:
            log.info("env %s taken from the first valid episode (from %s)", spec.env_id, key_actor)
            self._set_env(spec)
        assert self.storage is not None
        self.storage.add(
            arrays.observation, arrays.achieved_goal, arrays.desired_goal, arrays.action, arrays.success, phase
        )
        self.limiter.insert()
        self.quality.add(phase, episode_quality(arrays.achieved_goal, arrays.success, spec))
        if self.record is not None and source == "wire":
            episode.stored_phase = phase  # type: ignore[assignment]
            self.record.write(key, episode)
        return True

    def _count_received(self, actor: str, restarts: int, index: int) -> None:
        last = self.ledger.actors.get(actor)
        last_seen = (last.restarts, last.next_index - 1) if last is not None else (0, 0)
        missing = self.ledger.count(actor, restarts, index)
        if missing:
            self.bad_input.warning(
                "gap",
                "%d episodes from %s never arrived: after (restarts %d, index %d) came (restarts %d, index %d)",
                missing,
                actor,
                *last_seen,
                restarts,
                index,
            )

    def load(self, paths: tuple[Path, ...]) -> None:
        """Preload MCAP logs; episodes keep their recorded stored_phase. A cut-off log loads up
        to its last complete chunk."""
        for path in paths:
            result = LoadResult(Path(path))
            before = self.storage.inserted_episodes if self.storage else 0
            for topic, data, _ in read_episodes(path, result):
                try:
                    recorded = Episode.FromString(data).stored_phase
                except Exception:  # ingest counts the bad payload itself
                    recorded = 0
                # A branch's replay loads its prefix's log, recorded under the prefix's run name.
                key = self.keys.as_own_episode_key(topic)
                self.ingest(key, data, stored_phase=int(recorded) or self.phase, source=f"logged ({path})")
            loaded = (self.storage.inserted_episodes if self.storage else 0) - before
            self.logged_episodes += loaded
            if result.truncated:
                log.warning("load %s: stopped early (%s), as after a crash", path, result.truncated)
            log.info("loaded %d of %d episodes from %s", loaded, result.episodes, path)
        if self.storage is not None:
            self.limiter.restore_neutral(self.storage.inserted_episodes)

    # -- sampling ------------------------------------------------------------------------

    def parse_sample_request(self, payload: bytes) -> SampleAsk:
        """A sample request checked, or RequestError (counted); the first request of a learner
        start sets the rate limiter's count to that learner's (`SampleToInsertRatio.follow`)."""
        self.sample_requests += 1
        request = self._request(SampleRequest, payload, "sample")
        size = int(request.batch_size)
        if not 1 <= size <= self.cfg.max_batch_size:
            details = f"batch_size {size} outside [1, {self.cfg.max_batch_size}]"
            self.reject("sample_bad_batch_size", "sample request: %s", details)
            raise RequestError("bad_batch_size", details)
        start, trained = int(request.learner_start), int(request.ratio_updates)
        change = self.limiter.follow(start, trained, run_buffer=self.logged_episodes > 0)
        if change is not None:
            log.info(
                "learner start %016x with %d updates at the ratio: the rate limiter counts %d batches at the "
                "ratio (%+d%s)",
                start,
                trained,
                self.limiter.sampled_batches,
                change,
                ": given back, to re-do" if change < 0 else ": owed from before this replay" if change else "",
            )
        return SampleAsk(size, start, new_start=change is not None)

    @property
    def stored_transitions(self) -> int:
        return self.storage.transitions if self.storage is not None else 0

    def can_sample(self) -> bool:
        return self.limiter.can_sample(self.stored_transitions)

    def sample(self, batch_size: int) -> SampleBatch:
        """One batch (the caller checked can_sample)."""
        assert self.storage is not None
        batch = self.sampler.sample(self.storage, batch_size)
        warmup = self.limiter.sample()
        self.sampled_batches += 1
        self.sampled_transitions += batch_size
        out = SampleBatch(
            phase=self.phase,  # type: ignore[arg-type]
            phase_epoch=self.phase_epoch,
            inserted_episodes=self.storage.inserted_episodes,
            inserted_transitions=self.storage.inserted_episodes * self.storage.shapes.steps,
            warmup=warmup,
            warmup_grant=self.limiter.warmup_grant,
        )
        self.quality.to_proto(out.quality)
        encode(batch.observation, out.observation)
        encode(batch.action, out.action)
        encode(batch.reward, out.reward)
        encode(batch.next_observation, out.next_observation)
        encode(batch.goal, out.goal)
        encode(batch.next_achieved_goal, out.next_achieved_goal)
        encode(batch.relabeled, out.relabeled)
        encode(batch.reward_phase, out.reward_phase)
        return out

    def update_pause(self) -> bool:
        return self.limiter.update_pause(self.stored_transitions)

    def samples_per_insert_equivalent(self) -> float:
        """The target in sampled transitions per inserted transition at the batch sizes served so
        far (0 before the first batch), for the deprecated wire fields `samples_per_insert`."""
        batches = self.sampled_batches
        if not batches:
            return 0.0
        steps = self.storage.shapes.steps if self.storage else self.limiter.steps
        return self.limiter.updates_per_episode * (self.sampled_transitions / batches) / steps

    def flow_control(self) -> FlowControl:
        """The flow signal actors obey, with the counts behind it."""
        inserted = self.storage.inserted_episodes if self.storage else 0
        return FlowControl(
            pause=self.limiter.paused,
            inserted_transitions=inserted * (self.storage.shapes.steps if self.storage else 0),
            sampled_transitions=self.sampled_transitions,
            samples_per_insert=self.samples_per_insert_equivalent(),
            updates_per_episode=self.limiter.updates_per_episode,
            inserted_episodes=inserted,
            sampled_batches=self.sampled_batches,
        )

    def grant_warmup(self, payload: bytes) -> ReplayStats:
        """A Warmup request: serve its updates beyond the ratio, actors paused meanwhile."""
        request = self._request(Warmup, payload, "warmup")
        if request.updates > MAX_WARMUP_UPDATES:
            details = f"{request.updates} warm-up updates, more than {MAX_WARMUP_UPDATES:,}"
            self.reject("warmup_too_many", "warm-up request: %s", details)
            raise RequestError("too_many", details)
        self.limiter.grant_warmup(int(request.updates), int(request.grant))
        if request.updates:
            log.info(
                "warm-up grant %d: %d updates beyond the ratio, actors paused until they are served",
                request.grant,
                request.updates,
            )
        else:
            log.info("warm-up grant %d: none (what was left of an earlier grant is dropped)", request.grant)
        return self.stats()

    # -- phases --------------------------------------------------------------------------

    def set_phase(self, payload: bytes) -> ReplayStats:
        request = self._request(SetPhase, payload, "phase")
        new = int(request.phase)
        if new not in (DENSE, SPARSE):
            self.reject("phase_bad_phase", "phase request for %s", phase_name(new) if new in (0, 1, 2) else new)
            raise RequestError("bad_phase", f"phase must be dense or sparse, got {new}")
        if not self.method.switches and new != self.method.initial_phase:
            self.reject("phase_refused", "method %s never switches", self.method.name)
            raise RequestError(
                "refused", f"method {self.method.name} stays {phase_name(self.method.initial_phase)}; no switch"
            )
        relabeled = self.storage.set_all_phases(new) if (request.recompute and self.storage is not None) else 0
        old = self.phase
        self.phase = new
        if new != old or relabeled:
            self.phase_epoch += 1
            log.info(
                "phase %s -> %s (epoch %d, recompute=%s: %d stored episodes re-rewarded)",
                phase_name(old),
                phase_name(new),
                self.phase_epoch,
                request.recompute,
                relabeled,
            )
        return self.stats()

    def _request(self, message: type[R], payload: bytes, what: str) -> R:
        """A request payload parsed, or RequestError; a bad one is counted as `<what>_<reason>`."""
        try:
            return parse(message, payload, max_bytes=MAX_REQUEST_BYTES)
        except CodecError as err:
            self.reject(f"{what}_{err.reason}", "%s request: %s", what, err)
            raise RequestError(err.reason, str(err)) from None

    # -- statistics ----------------------------------------------------------------------

    def stats(self) -> ReplayStats:
        storage = self.storage
        limiter = self.limiter
        steps = storage.shapes.steps if storage else limiter.steps
        inserted_eps = storage.inserted_episodes if storage else 0
        out = ReplayStats(
            episodes=storage.episodes if storage else 0,
            transitions=self.stored_transitions,
            inserted_episodes=inserted_eps,
            sampled_transitions=self.sampled_transitions,
            phase=self.phase,  # type: ignore[arg-type]
            phase_epoch=self.phase_epoch,
            dense_reward=self.cfg.rewards.dense_reward,
            method=self.cfg.rewards.method,
            capacity_transitions=storage.capacity_transitions if storage else (self.cfg.capacity // steps) * steps,
            evicted_episodes=storage.evicted_episodes if storage else 0,
            bytes_per_transition=storage.bytes_per_transition if storage else 0.0,
            sample_waits=limiter.stats.sample_waits,
            sample_wait_s=limiter.stats.sample_wait_s,
            insert_pauses=limiter.stats.insert_pauses,
            samples_per_insert=self.samples_per_insert_equivalent(),
            updates_per_episode=limiter.updates_per_episode,
            sampled_batches=self.sampled_batches,
            ratio_batches=limiter.sampled_batches,
            warmup_batches=limiter.warmup_batches,
            warmup_left=limiter.warmup_left,
            min_size_to_sample=limiter.min_size_to_sample,
            env_id=self.spec.env_id if self.spec else "",
            inserted_transitions=inserted_eps * steps,
            sample_requests=self.sample_requests,
            inserts_paused=limiter.paused,
            uptime_s=time.monotonic() - self.started,
        )
        for reason, count in self.rejected.items():
            out.rejected[reason] = count
        self.ledger.to_proto(out)
        self.quality.to_proto(out.quality)
        return out
