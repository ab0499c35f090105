"""One env worker process: its own Zenoh session, env, seed and actor id.

The worker collects whole episodes and publishes each as one `Episode` (reliable, blocking),
so a crash loses at most the episode in hand and never sends part of one. Between episodes it
applies the newest weights, serves evaluation requests and obeys the replay's flow signal.
Zenoh callbacks only parse and hand over (under a lock or through a queue); all env and
network work happens on the worker's own loop.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from collections import Counter, deque

import numpy as np
import torch
import zenoh

from d2sr.actor import EXIT_NO_SESSION
from d2sr.actor.policy import Exploration, Policy, WeightsError
from d2sr.core import codec
from d2sr.core.config import ActorConfig
from d2sr.core.envs import env_spec, make_env
from d2sr.core.keys import Keys
from d2sr.core.plugins import load_env_spec
from d2sr.core.python_logging import RateLimitedLogger, setup_logging
from d2sr.core.rollout import EpisodeArrays, collect_episode
from d2sr.core.seeding import Purpose, stream
from d2sr.core.shutdown import stop_on_signals, stop_with_parent
from d2sr.core.transport import TransportError, fetch_latest, open_session, reliable_publisher, subscribe
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ActorStatus, EvalRequest, EvalResult
from d2sr.v1.replay_pb2 import FlowControl

log = logging.getLogger("d2sr.actor.worker")

RATE_LOG_S = 10.0
"""Period of the steps/s log line."""
EVAL_WEIGHTS_WAIT_S = 5.0
"""How long an evaluation waits for the requested weights version before using the newest."""
MAX_EVAL_EPISODES = 1000
MAX_CONTROL_BYTES = 64 * 1024
IDLE_S = 0.05
"""Poll period while paused."""


def worker_streams(
    cfg: ActorConfig, slot: int, restarts: int
) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """(exploration, training episode seeds, test episode seeds) of one worker incarnation.

    A restarted worker, a resumed run (its start) and a branch (its seed stream) take new
    streams, so none repeats the episodes of another (d2sr.core.seeding)."""
    entropy = stream(
        Purpose.ACTOR_WORKER,
        seed=cfg.seed,
        start=cfg.streams.start,
        seed_stream=cfg.streams.seed_stream,
        slot=slot,
        restarts=restarts,
    )
    exploration, train_seeds, eval_seeds = (np.random.default_rng(s) for s in entropy.spawn(3))
    return exploration, train_seeds, eval_seeds


def episode_message(
    arrays: EpisodeArrays, *, env_id: str, actor_id: str, index: int, weights_version: int, phase: int
) -> Episode:
    msg = Episode(
        env_id=env_id,
        actor_id=actor_id,
        episode_index=index,
        weights_version=weights_version,
        phase=phase,  # type: ignore[arg-type]
        collected_unix_s=time.time(),
        seed=arrays.seed,
    )
    codec.encode(arrays.observation, msg.observation)
    codec.encode(arrays.achieved_goal, msg.achieved_goal)
    codec.encode(arrays.desired_goal, msg.desired_goal)
    codec.encode(arrays.action, msg.action)
    codec.encode(arrays.is_success, msg.is_success)
    return msg


def eval_result(
    episodes: list[EpisodeArrays], *, request: EvalRequest, actor_id: str, weights_version: int, phase: int
) -> EvalResult:
    return EvalResult(
        weights_version=weights_version,
        episodes=len(episodes),
        success_rate=float(np.mean([e.success for e in episodes])) if episodes else 0.0,
        mean_final_distance=float(np.mean([e.final_distance for e in episodes])) if episodes else float("nan"),
        actor_id=actor_id,
        request_id=request.request_id,
        epoch=request.epoch,
        phase=phase,  # type: ignore[arg-type]
    )


class Rejections:
    """Bad input counted by reason and logged rate-limited; safe from any thread."""

    def __init__(self, logger: logging.Logger) -> None:
        self._lock = threading.Lock()
        self._log = RateLimitedLogger(logger)
        self.counts: Counter[str] = Counter()

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)

    def reject(self, what: str, reason: str, message: str) -> None:
        with self._lock:
            self.counts[f"{what}:{reason}"] += 1
            self._log.warning(f"{what}:{reason}", "ignored %s (%s): %s", what, reason, message)


class FlowGate:
    """Whether a training episode may start: some replay is alive (liveliness) and the newest
    FlowControl does not say pause. Fed from Zenoh callbacks."""

    def __init__(self, keys: Keys, rejections: Rejections) -> None:
        self._keys = keys
        self._rejections = rejections
        self._lock = threading.Lock()
        self._replays: set[str] = set()
        self._pause = False

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        parsed = self._keys.parse_alive(str(sample.key_expr))
        if parsed is None or parsed[0] != "replay":
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._replays.add(parsed[1])
            else:
                self._replays.discard(parsed[1])
                if not self._replays:
                    self._pause = False  # a replay that comes back says pause itself if it must

    def on_flow(self, sample: zenoh.Sample) -> None:
        try:
            flow = codec.parse(FlowControl, sample.payload.to_bytes(), max_bytes=MAX_CONTROL_BYTES)
        except codec.CodecError as err:
            self._rejections.reject("flow", err.reason, str(err))
            return
        with self._lock:
            self._pause = flow.pause

    def blocked(self) -> str | None:
        """Why a training episode must wait now, or None."""
        with self._lock:
            if not self._replays:
                return "no replay alive"
            if self._pause:
                return "replay says pause"
            return None


class Worker:
    """The loop of one worker; `run` returns when `stop` is set."""

    def __init__(self, cfg: ActorConfig, slot: int, restarts: int, session: zenoh.Session) -> None:
        self.cfg = cfg
        self.slot = slot
        self.restarts = restarts
        self.session = session
        self.keys = Keys(cfg.run)
        self.actor_id = cfg.actor_id(slot)
        if cfg.env_spec is not None:  # a worker is a fresh process: the plug-in joins its env table too
            load_env_spec(cfg.env_spec)
        self.spec = env_spec(cfg.env)
        self.env = make_env(cfg.env)
        self.rng, self.train_seeds, self.eval_seeds = worker_streams(cfg, slot, restarts)
        self.policy = Policy(self.spec, cfg.run, Exploration.of(cfg), self.rng)
        self.rejections = Rejections(log)
        self.flow = FlowGate(self.keys, self.rejections)
        self._weights_inbox: deque[bytes] = deque(maxlen=64)
        self._weights_lock = threading.Lock()
        self._evals: queue.Queue[EvalRequest] = queue.Queue(maxsize=64)
        self._status_lock = threading.Lock()
        self.episodes = 0
        self.env_steps = 0
        self.paused = False
        self.steps_per_s = 0.0
        # In declaration order; `close` undeclares them in reverse.
        self._declared: list[zenoh.Publisher | zenoh.Subscriber | zenoh.Queryable | zenoh.LivelinessToken] = []
        self._parent = os.getppid()  # the supervisor; when it changes, the supervisor is gone

    # ---- Zenoh callbacks: parse or hand over, never block -------------------------------------

    def _on_weights(self, sample: zenoh.Sample) -> None:
        self._queue_weights(sample.payload.to_bytes())

    def _queue_weights(self, payload: bytes) -> None:
        with self._weights_lock:
            self._weights_inbox.append(payload)

    def _on_eval(self, sample: zenoh.Sample) -> None:
        try:
            request = codec.parse(EvalRequest, sample.payload.to_bytes(), max_bytes=MAX_CONTROL_BYTES)
        except codec.CodecError as err:
            self.rejections.reject("eval_request", err.reason, str(err))
            return
        if not 0 < request.episodes <= MAX_EVAL_EPISODES:
            self.rejections.reject(
                "eval_request", "bad_episodes", f"episodes={request.episodes}, must be in 1..{MAX_EVAL_EPISODES}"
            )
            return
        try:
            self._evals.put_nowait(request)
        except queue.Full:
            self.rejections.reject("eval_request", "queue_full", f"request {request.request_id} dropped")

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.actor_status(self.actor_id), self.status().SerializeToString())

    def status(self) -> ActorStatus:
        with self._status_lock:
            status = ActorStatus(
                actor_id=self.actor_id,
                env_id=self.cfg.env,
                episodes=self.episodes,
                env_steps=self.env_steps,
                steps_per_s=self.steps_per_s,
                weights_version=self.policy.version,
                restarts=self.restarts,
                paused=self.paused,
                pid=os.getpid(),
            )
        status.rejected.update(self.rejections.snapshot())
        return status

    # ---- the loop ------------------------------------------------------------------------------

    def declare(self) -> None:
        s, k = self.session, self.keys
        self._publisher = reliable_publisher(s, k.episodes(self.actor_id))
        self._eval_publisher = reliable_publisher(s, k.eval)
        self._declared += [
            self._publisher,
            self._eval_publisher,
            subscribe(s, k.weights, self._on_weights),
            subscribe(s, k.evaluate(self.actor_id), self._on_eval),
            subscribe(s, k.replay_flow, self.flow.on_flow),
            s.liveliness().declare_subscriber(k.all_alive, self.flow.on_liveliness, history=True),
            s.declare_queryable(k.actor_status(self.actor_id), self._on_status, complete=True),
        ]
        # Late joiner: the learner's queryable serves the newest weights (subscriber first, so
        # nothing published in between is missed).
        latest = fetch_latest(s, k.weights)
        if latest is not None:
            self._queue_weights(latest)
        self._declared.append(s.liveliness().declare_token(k.alive("actor", self.actor_id)))

    def _drain_weights(self) -> None:
        with self._weights_lock:
            payloads = list(self._weights_inbox)
            self._weights_inbox.clear()
        for payload in payloads:
            try:
                self.policy.offer(payload)
            except WeightsError as err:
                self.rejections.reject("weights", err.reason, str(err))

    def _commit_weights(self) -> None:
        self._drain_weights()
        loaded = self.policy.commit()
        if loaded is not None:
            log.info("using weights version %d (phase %s)", loaded.version, loaded.phase)

    def _episode(self, seed: int, *, deterministic: bool, stop: threading.Event) -> EpisodeArrays | None:
        def act(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
            self._drain_weights()  # validate arrivals as they come; used from the next episode
            return self.policy.act(obs, goal, deterministic=deterministic)

        arrays = collect_episode(
            self.env,
            self.spec,
            act,
            seed=seed,
            obs_noise=self.cfg.obs_noise,
            rng=self.rng,
            should_stop=lambda: stop.is_set() or self._orphaned(),
        )
        if arrays is not None:
            with self._status_lock:
                self.env_steps += self.spec.episode_steps
        return arrays

    def _serve_eval(self, request: EvalRequest, stop: threading.Event) -> None:
        deadline = time.monotonic() + EVAL_WEIGHTS_WAIT_S
        self._commit_weights()
        while self.policy.version < request.weights_version and time.monotonic() < deadline and not stop.is_set():
            stop.wait(IDLE_S)
            self._commit_weights()
        if self.policy.version < request.weights_version:
            log.warning(
                "eval request %d asks for weights version %d; evaluating the newest, version %d",
                request.request_id,
                request.weights_version,
                self.policy.version,
            )
        if self.policy.weights is None:
            log.warning("eval request %d before any weights: evaluating uniformly random actions", request.request_id)
        episodes: list[EpisodeArrays] = []
        for _ in range(request.episodes):
            arrays = self._episode(int(self.eval_seeds.integers(2**31)), deterministic=True, stop=stop)
            if arrays is None:
                return  # stopping: a partial evaluation is not reported
            episodes.append(arrays)
        result = eval_result(
            episodes,
            request=request,
            actor_id=self.actor_id,
            weights_version=self.policy.version,
            phase=self.policy.phase,
        )
        self._eval_publisher.put(result.SerializeToString())
        log.info(
            "eval request %d (epoch %d): %d episodes, success %.2f, final distance %.3f, weights %d",
            request.request_id,
            request.epoch,
            result.episodes,
            result.success_rate,
            result.mean_final_distance,
            result.weights_version,
        )

    def _orphaned(self) -> bool:
        return os.getppid() != self._parent

    def run(self, stop: threading.Event) -> None:
        self.declare()
        log.info("worker %s ready: slot %d, pid %d, restarts %d", self.actor_id, self.slot, os.getpid(), self.restarts)
        window_start, window_steps = time.monotonic(), 0
        waiting_since: str | None = None
        while not stop.is_set():
            if self._orphaned():
                log.warning("supervisor is gone; stopping")
                break
            while not self._evals.empty() and not stop.is_set():
                self._serve_eval(self._evals.get_nowait(), stop)
            self._commit_weights()
            reason = self.flow.blocked()
            with self._status_lock:
                self.paused = reason is not None
            if reason is not None:
                if waiting_since != reason:
                    log.info("waiting before the next episode: %s", reason)
                    waiting_since = reason
                stop.wait(IDLE_S)
            else:
                if waiting_since is not None:
                    log.info("collecting again")
                    waiting_since = None
                self._train_episode(stop)
            now = time.monotonic()
            if now - window_start >= RATE_LOG_S:
                steps = self.env_steps
                rate = (steps - window_steps) / (now - window_start)
                with self._status_lock:
                    self.steps_per_s = rate
                log.info(
                    "%.0f env steps/s; %d episodes, weights version %d%s",
                    rate,
                    self.episodes,
                    self.policy.version,
                    " (paused)" if self.paused else "",
                )
                window_start, window_steps = now, steps

    def _train_episode(self, stop: threading.Event) -> None:
        start = time.monotonic()
        arrays = self._episode(int(self.train_seeds.integers(2**31)), deterministic=False, stop=stop)
        if arrays is None:
            return
        msg = episode_message(
            arrays,
            env_id=self.cfg.env,
            actor_id=self.actor_id,
            index=self.episodes,
            weights_version=self.policy.version,
            phase=self.policy.phase,
        )
        msg.restarts = self.restarts  # the incarnation: (restarts, episode_index) orders this worker's episodes
        self._publisher.put(msg.SerializeToString())
        with self._status_lock:
            self.episodes += 1
            if self.steps_per_s == 0.0:  # until the first rate window closes
                self.steps_per_s = self.spec.episode_steps / max(time.monotonic() - start, 1e-9)

    def close(self) -> None:
        """Undeclare what `declare` declared, the liveliness token first (the replay and the
        learner see the worker leave before its subscribers go), then close the env."""
        while self._declared:
            entity = self._declared.pop()
            try:
                entity.undeclare()
            except zenoh.ZError as err:  # a session already closing: the entity goes with it
                log.debug("undeclare failed: %s", err)
        self.env.close()


def run_worker(cfg: ActorConfig, slot: int, restarts: int, supervisor_pid: int) -> None:
    """Entry point of a worker process (forked by the supervisor's forkserver); it stops when
    the supervisor dies, however it dies."""
    actor_id = cfg.actor_id(slot)
    setup_logging(cfg.log_level, name=f"[{actor_id}]")
    torch.set_num_threads(1)
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
    stop = threading.Event()
    stop_on_signals(stop)
    stop_with_parent(stop, log, parent_pid=supervisor_pid)
    try:
        session = open_session(cfg)
    except TransportError as err:
        log.error("%s", err)
        raise SystemExit(EXIT_NO_SESSION) from None
    worker: Worker | None = None
    try:
        worker = Worker(cfg, slot, restarts, session)
        worker.run(stop)
    finally:
        if worker is not None:
            worker.close()
        session.close()
    log.info("worker %s stopped", actor_id)
