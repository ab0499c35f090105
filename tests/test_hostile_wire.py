"""More than 10 000 hostile payloads over Zenoh on every key that takes input, against real
replay, learner and actor processes that keep running a real (small) training loop:

- episodes (replay subscriber), from another process, with valid episodes interleaved;
- replay/sample and replay/phase (replay queryables);
- control (learner queryable) and eval (learner subscriber);
- weights and evaluate/<actor> (actor subscribers).

Every rejection is counted by the reason an independent oracle predicts (ReplayStats.rejected,
ActorStatus.rejected, the learner's status line), nothing valid is refused, stored data read
back through sampling is bit-exact before and after, and no process crashes or restarts.
"""

from __future__ import annotations

import re
import threading
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support.bus import actor_status, control, publish_from_process, replay_stats
from support.data import coded_arrays, make_episode
from support.hostile import damaged, mutate_tensor, varint
from support.oracles import oracle_episode
from support.processes import ServiceProcess, wait_until

from d2sr.core import codec
from d2sr.core.keys import Keys
from d2sr.core.transport import TransportError, query_one, reliable_publisher
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ControlRequest, EvalRequest, EvalResult, PolicyWeights
from d2sr.v1.replay_pb2 import SampleBatch, SampleRequest, SetPhase
from d2sr.v1.tensor_pb2 import RewardPhase

ENV = "FetchReach-v4"
T = 50
MAX_PAYLOAD = 40_000
FIELDS = ("observation", "achieved_goal", "desired_goal", "action", "is_success")
COUNTS = {
    "episodes": 6000,
    "sample": 1500,
    "phase": 1500,
    "control": 1000,
    "eval": 500,
    "weights": 500,
    "evaluate": 500,
}


def unparsable(rng: np.random.Generator, message: type, size: int) -> bytes:
    """Random bytes that `message` cannot parse (checked)."""
    while True:
        data = rng.bytes(int(rng.integers(1, size)))
        try:
            message.FromString(data)
        except Exception:
            return data


def hostile_episode(rng: np.random.Generator, i: int) -> tuple[str, bytes]:
    """(actor id of the key, payload) of one hostile episode: a valid one mutated by class."""
    actor = "h-0"
    ep = make_episode(coded_arrays(10_000 + i, ENV), env_id=ENV, actor_id=actor, index=i)
    kind = i % 12
    field = getattr(ep, FIELDS[int(rng.integers(len(FIELDS)))])
    if kind == 0:
        return actor, unparsable(rng, Episode, 600)
    if kind == 1:  # truncated (parses or not: the oracle decides the reason)
        payload = ep.SerializeToString()
        return actor, payload[: int(rng.integers(1, len(payload) - 100))]
    if kind == 2:
        del field.shape[:]
        field.shape.extend(int(x) for x in rng.integers(-3, 60, int(rng.integers(0, 4))))
    elif kind == 3:
        mutate_tensor(field, ("dtype", int(rng.choice([0, 2, 3, 4, 5, 6, 7, 99]))))
    elif kind == 4:
        mutate_tensor(field, ("as_float64",))
    elif kind == 5:
        mutate_tensor(field, ("value", int(rng.integers(10**6)), float(rng.choice([np.nan, np.inf, -np.inf]))))
    elif kind == 6:
        mutate_tensor(field, ("data_cut", int(rng.integers(1, 40))))
    elif kind == 7:
        return actor, ep.SerializeToString() + b"\x9a\x06" + varint(MAX_PAYLOAD) + b"\x00" * MAX_PAYLOAD
    elif kind == 8:
        ep.env_id = str(rng.choice(["FetchPush-v4", "CartPole-v1", "", "fetchreach-v4"]))
    elif kind == 9:
        return "h-1", ep.SerializeToString()  # the key of another actor
    elif kind == 10:
        mutate_tensor(ep.is_success, ("value", int(rng.integers(T)), float(rng.choice([0.5, 2.0, -1.0]))))
    else:
        how = (str(rng.choice(["flip", "insert"])), float(rng.random()), int(rng.integers(1, 256)))
        if how[0] == "insert":
            how = (how[0], how[1], rng.bytes(int(rng.integers(1, 8))))
        payload = damaged(ep.SerializeToString(), how)
        return actor, payload
    return actor, ep.SerializeToString()


def request_reason(message: type, payload: bytes, limit: int, valid: Callable[[object], str | None]) -> str | None:
    if len(payload) > limit:
        return "oversized"
    try:
        parsed = message.FromString(payload)
    except Exception:
        return "unparsable"
    return valid(parsed)


def hostile_requests(rng: np.random.Generator, message: type, n: int, make: Callable[[int], bytes]) -> list[bytes]:
    out = []
    for i in range(n):
        out.append(unparsable(rng, message, 40) if i % 3 == 0 else make(i))
    return out


def coded_ok(batch: SampleBatch, sent: set[int]) -> tuple[int, set[int]]:
    """Transitions of the test's coded episodes in `batch`, checked bit-exact against their code."""
    obs = codec.decode(batch.observation, "o")
    nxt = codec.decode(batch.next_observation, "n")
    act = codec.decode(batch.action, "a")
    mine = obs[:, 2] == 7.0
    o, n, a = obs[mine], nxt[mine], act[mine]
    t = o[:, 1]
    assert np.all(t == np.round(t)) and np.all((t >= 0) & (t < T))
    np.testing.assert_array_equal(n[:, 0], o[:, 0])
    np.testing.assert_array_equal(n[:, 1], t + 1)
    np.testing.assert_array_equal(n[:, 2], 7.0)
    np.testing.assert_array_equal(o[:, 3:], 0.0)
    np.testing.assert_array_equal(a[:, 0], t)
    np.testing.assert_array_equal(a[:, 1:], 0.0)
    ids = {int(x) for x in o[:, 0]}
    assert ids <= sent, f"transitions of episodes never sent as valid: {sorted(ids - sent)[:5]}"
    return int(mine.sum()), ids


def run_parallel(items: list, work: Callable[[object], None], threads: int = 8) -> None:
    errors: list[BaseException] = []
    chunks = [items[i::threads] for i in range(threads)]

    def loop(chunk: list) -> None:
        try:
            for item in chunk:
                work(item)
        except BaseException as err:  # surfaced in the test thread
            errors.append(err)

    workers = [threading.Thread(target=loop, args=(c,)) for c in chunks]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    if errors:
        raise errors[0]


@pytest.mark.slow
def test_ten_thousand_hostile_payloads_on_every_input_key(
    service: Callable[..., ServiceProcess],
    hub: zenoh.Session,
    connect_args: list[str],
    endpoint: str,
    run_name: str,
    tmp_path: Path,
) -> None:
    keys = Keys(run_name)
    rng = np.random.default_rng(2026)
    replay = service(
        "d2sr.replay.main",
        *("--run", run_name, "--env", ENV, "--no-rate-limit", "--min-size-to-sample", "100"),
        *("--max-payload-bytes", str(MAX_PAYLOAD), "--max-batch-size", "4096", "--capacity", "200000"),
        *connect_args,
    )
    replay.wait_for_log("replay ready", 60)
    learner = service(
        "d2sr.learner.main",
        *("--run", run_name, "--env", ENV, "--profile", "cpu", "--out-dir", str(tmp_path / "run")),
        *("--hidden-sizes", "32", "32", "--batch-size", "64", "--switch-epoch", "0", "--eval-timeout-s", "3"),
        *connect_args,
    )
    actor = service("d2sr.actor.main", "--run", run_name, "--env", ENV, "--n", "1", "--id-prefix", "h", *connect_args)
    learner.wait_for_log("learner ready", 90)
    actor.wait_for_log("worker h-0 ready", 90)

    # Valid traffic first: 20 coded episodes; a sample of stored data to compare later.
    sent_valid: set[int] = set(range(20))
    publish_from_process(
        tmp_path,
        endpoint,
        [
            (keys.episodes("h-0"), make_episode(coded_arrays(e, ENV), ENV, "h-0", e).SerializeToString())
            for e in range(20)
        ],
    )
    wait_until(lambda: replay_stats(hub, run_name).inserted_episodes >= 20, 30, "the valid episodes stored")
    before_rows, _ = coded_ok(
        SampleBatch.FromString(query_one(hub, keys.replay_sample, SampleRequest(batch_size=4096).SerializeToString())),
        sent_valid,
    )
    assert before_rows > 0

    # 1. Episodes from another process: hostile ones, a valid one every 100.
    expected: Counter[str] = Counter()
    items: list[tuple[str, bytes]] = []
    for i in range(COUNTS["episodes"]):
        actor_id, payload = hostile_episode(rng, i)
        reason = oracle_episode(payload, actor_id, MAX_PAYLOAD)
        if reason is None:  # a damage that happened to leave a valid episode: not hostile, skip it
            continue
        expected[reason] += 1
        items.append((keys.episodes(actor_id), payload))
        if i % 100 == 99:
            e = 20 + i // 100
            sent_valid.add(e)
            items.append((keys.episodes("h-0"), make_episode(coded_arrays(e, ENV), ENV, "h-0", e).SerializeToString()))
    hostile_episodes = sum(expected.values())
    publish_from_process(tmp_path, endpoint, items)

    # 2. Sample and phase requests at the replay, control requests at the learner.
    def sample_payload(i: int) -> bytes:
        return (
            SampleRequest(batch_size=int(rng.choice([0, 4097, 2**32 - 1]))).SerializeToString()
            if i % 3 == 1
            else b"\x08\x01" * (2100 + i % 50)
        )

    def phase_payload(i: int) -> bytes:
        return b"\x08" + varint(int(rng.choice([0, 3, 7, 99, 2**31]))) if i % 3 == 1 else b"\x08\x02" * 2100

    request_sets = [
        (
            keys.replay_sample,
            SampleRequest,
            4096,
            hostile_requests(rng, SampleRequest, COUNTS["sample"], sample_payload),
            lambda m: None if 1 <= m.batch_size <= 4096 else "bad_batch_size",
            "sample_",
        ),
        (
            keys.replay_phase,
            SetPhase,
            4096,
            hostile_requests(rng, SetPhase, COUNTS["phase"], phase_payload),
            lambda m: None if m.phase in (1, 2) else "bad_phase",
            "phase_",
        ),
    ]
    for key, message, limit, payloads, valid, prefix in request_sets:
        reasons = [request_reason(message, p, limit, valid) for p in payloads]
        assert None not in reasons  # every one is hostile (a valid SetPhase would really switch)
        expected.update(prefix + r for r in reasons)  # type: ignore[operator]

        def ask(item: tuple[bytes, str], key: str = key) -> None:
            with pytest.raises(TransportError, match=item[1]):
                query_one(hub, key, item[0], timeout_s=20)

        run_parallel(list(zip(payloads, reasons, strict=True)), ask)

    control_payloads = hostile_requests(
        rng,
        ControlRequest,
        COUNTS["control"],
        lambda i: (
            ControlRequest(command=str(rng.choice(["jump", "SWITCH", "reset", "", "status "]))).SerializeToString()
            if i % 3 == 1
            else b"\x0a\x80\x40" + b"s" * 8192
        ),
    )
    control_rejected = sum(1 for p in control_payloads if request_reason(ControlRequest, p, 4096, lambda m: None))

    def ask_control(payload: bytes) -> None:
        reply = control(hub, run_name, payload)
        assert not reply.ok
        assert re.match(r"(unparsable|oversized|unknown command)", reply.message), reply.message

    run_parallel(control_payloads, ask_control)

    # 3. Eval results at the learner, weights and evaluation requests at the actor.
    eval_pub = reliable_publisher(hub, keys.eval)
    for i in range(COUNTS["eval"]):
        eval_pub.put(unparsable(rng, EvalResult, 60) if i % 2 else b"\x00" * (64 * 1024 + 1))
    weights_pub = reliable_publisher(hub, keys.weights)
    evaluate_pub = reliable_publisher(hub, keys.evaluate("h-0"))
    want_actor: Counter[str] = Counter(
        {k: v for k, v in actor_status(hub, run_name, "h-0").rejected.items() if not k.startswith("flow")}
    )  # before the flood (the same weights from the subscriber and the late-joiner fetch: stale)
    current = PolicyWeights.FromString(query_one(hub, keys.weights, timeout_s=10))
    for burst in range(10):  # paced: a worker keeps at most 64 unread weights payloads
        for i in range(COUNTS["weights"] // 10):
            reason, payload = hostile_weights(rng, current, burst * 50 + i)
            want_actor[f"weights:{reason}"] += 1
            weights_pub.put(payload)
        for i in range(COUNTS["evaluate"] // 10):
            if i % 2:
                want_actor["eval_request:unparsable"] += 1
                evaluate_pub.put(unparsable(rng, EvalRequest, 40))
            else:
                want_actor["eval_request:bad_episodes"] += 1
                evaluate_pub.put(
                    EvalRequest(request_id=i, episodes=int(rng.choice([0, 1001, 2**31]))).SerializeToString()
                )
        wait_until(
            lambda: (
                sum(v for k, v in actor_status(hub, run_name, "h-0").rejected.items() if not k.startswith("flow"))
                >= sum(want_actor.values())
            ),
            30,
            f"weights burst {burst} counted",
        )

    # Every rejection counted by its reason; nothing valid refused; stored data bit-exact.
    got = wait_until(
        lambda: (s := replay_stats(hub, run_name)) and sum(s.rejected.values()) >= sum(expected.values()) and s,
        120,
        "every hostile payload counted at the replay",
    )
    assert dict(got.rejected) == dict(expected)
    status = actor_status(hub, run_name, "h-0")
    assert {k: v for k, v in status.rejected.items() if not k.startswith("flow")} == dict(want_actor)
    wait_until(
        lambda: (
            replay_stats(hub, run_name).inserted_episodes
            == len(sent_valid) + actor_status(hub, run_name, "h-0").episodes
        ),
        30,
        "every valid episode (the test's and the actor's) stored",
    )
    rows = 0
    seen: set[int] = set()
    for _ in range(4):
        batch = SampleBatch.FromString(
            query_one(hub, keys.replay_sample, SampleRequest(batch_size=4096).SerializeToString())
        )
        n, ids = coded_ok(batch, sent_valid)
        rows, seen = rows + n, seen | ids
    assert rows > 0 and len(seen) > 20  # episodes sent during the flood are in the samples too
    line = control(hub, run_name, ControlRequest(command="status").SerializeToString())
    assert line.ok and f"rejected: {control_rejected} control requests" in line.message
    assert f"{COUNTS['eval']} eval results" in line.message
    # Valid weights still flow to the actor; nothing restarted; every process alive.
    latest = PolicyWeights.FromString(query_one(hub, keys.weights, timeout_s=10))
    wait_until(
        lambda: actor_status(hub, run_name, "h-0").weights_version >= latest.version, 30, "the actor on valid weights"
    )
    assert actor_status(hub, run_name, "h-0").restarts == 0 and "died" not in actor.log()
    assert replay.alive() and learner.alive() and actor.alive()
    total = hostile_episodes + sum(COUNTS[k] for k in ("sample", "phase", "control", "eval", "weights", "evaluate"))
    print(f"\nhostile payloads sent: {total} ({hostile_episodes} episodes); replay rejected {dict(got.rejected)}")
    assert total >= 10_000
    for proc in (actor, learner, replay):
        assert proc.terminate() == 0
        assert "Traceback" not in proc.log_path.read_text(errors="replace"), proc.module


def hostile_weights(rng: np.random.Generator, valid: PolicyWeights, i: int) -> tuple[str, bytes]:
    """(reason the actor must give, payload) of one hostile PolicyWeights."""
    w = PolicyWeights()
    w.CopyFrom(valid)
    w.version = 10**15 + i  # newer than anything real: only the damage is wrong
    kind = i % 8
    if kind == 0:
        return "unparsable", unparsable(rng, PolicyWeights, 80)
    if kind == 1:
        w.run = "someone-else"
        return "other_run", w.SerializeToString()
    if kind == 2:
        w.env_id = "FetchPush-v4"
        return "other_env", w.SerializeToString()
    if kind == 3:
        w.version = 0
        return "stale_version", w.SerializeToString()
    if kind == 4:
        del w.hidden_sizes[:]
        w.hidden_sizes.extend([65536, 65536, 65536])
        return "bad_shape", w.SerializeToString()
    if kind == 5:
        mutate_tensor(w.actor[int(rng.integers(len(w.actor)))].tensor, ("value", int(rng.integers(10**6)), np.nan))
        return "non_finite", w.SerializeToString()
    if kind == 6:
        w.observation_normalizer.clip = -1.0
        return "bad_value", w.SerializeToString()
    w.phase = RewardPhase.REWARD_PHASE_SPARSE
    raw = w.SerializeToString() + b"\x20\x07"  # phase = 7 (field 4, varint), the last value wins
    return "bad_phase", raw
