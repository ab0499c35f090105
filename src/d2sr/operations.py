"""What the operator commands do on a running system, over Zenoh: `switch` asks the run's learner
to switch to the sparse reward now, `status` gathers one screen of which services are alive and
how they are doing (the replay's size, rates and the episodes it received from each actor, the
learner's epoch and phase, each actor's steps/s). `d2sr switch` and `d2sr status` call them."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import zenoh

from d2sr.core.codec import CodecError, parse
from d2sr.core.config import ServiceConfig
from d2sr.core.keys import Keys
from d2sr.core.methods import phase_name
from d2sr.core.transport import LOCAL_HUB, TransportError, alive, open_session, query_one
from d2sr.v1.learner_pb2 import ActorStatus, ControlReply, ControlRequest, LearnerMetrics
from d2sr.v1.replay_pb2 import ReplayStats


@dataclass
class OperatorConfig(ServiceConfig):
    """Settings of an operator command (reaches the run through `d2sr train`'s local hub
    tcp/127.0.0.1:7447 and Zenoh's default discovery, unless --connect/--zenoh-config say otherwise)."""

    timeout: float = 10.0
    """Seconds to wait for the services to answer."""

    def validate(self) -> None:
        super().validate()
        if not self.timeout > 0:
            from d2sr.core.config import ConfigError

            raise ConfigError(f"timeout must be > 0, got {self.timeout}")


def open_operator_session(cfg: OperatorConfig) -> zenoh.Session:
    if not cfg.connect and cfg.zenoh_config is None:
        cfg.connect = (LOCAL_HUB,)
    try:
        return open_session(cfg)
    except TransportError as err:
        print(f"d2sr: error: {err}", file=sys.stderr)
        raise SystemExit(1) from None


def wait_for_role(session: zenoh.Session, keys: Keys, role: str, timeout_s: float) -> list[str]:
    """Ids of the `role` services alive within `timeout_s` (peers need a moment to meet)."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = [p[1] for k in alive(session, keys.all_alive, 0.5) if (p := keys.parse_alive(k)) and p[0] == role]
        if found or time.monotonic() >= deadline:
            return found
        time.sleep(0.2)


def discover(session: zenoh.Session, keys: Keys, timeout_s: float, settle_s: float = 1.0) -> list[tuple[str, str]]:
    """(role, id) of every service alive. A new peer meets the others one by one (gossip),
    so wait until the set has not grown for `settle_s`, or until `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    found: set[tuple[str, str]] = set()
    changed = time.monotonic()
    while time.monotonic() < deadline:
        now = {p for k in alive(session, keys.all_alive, 0.5) if (p := keys.parse_alive(k))}
        if not now <= found:
            found |= now
            changed = time.monotonic()
        elif found and time.monotonic() - changed >= settle_s:
            break
        time.sleep(0.1)
    return sorted(found)


def switch(cfg: OperatorConfig) -> int:
    keys = Keys(cfg.run)
    session = open_operator_session(cfg)
    try:
        start = time.monotonic()
        if not wait_for_role(session, keys, "learner", cfg.timeout):
            print(
                f"d2sr switch: no learner of run {cfg.run!r} answered within {cfg.timeout:g} s "
                "(is it running? check --run and --connect)",
                file=sys.stderr,
            )
            return 1
        remaining = max(0.5, cfg.timeout - (time.monotonic() - start))
        try:
            payload = query_one(session, keys.control, ControlRequest(command="switch").SerializeToString(), remaining)
            reply = parse(ControlReply, payload)
        except (TransportError, CodecError) as err:
            print(f"d2sr switch: {err}", file=sys.stderr)
            return 1
    finally:
        session.close()
    if reply.ok:
        print(
            f"switched run {cfg.run!r} to {phase_name(reply.phase)} at {reply.env_steps:,} env steps, "
            f"{reply.updates:,} updates; networks reset: {'yes' if reply.reset_done else 'no'}"
        )
        return 0
    print(f"not switched: {reply.message}", file=sys.stderr)
    return 1


def _ask(session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float) -> bytes | None:
    try:
        return query_one(session, key, payload, timeout_s)
    except TransportError:
        return None


def received_lines(stats: ReplayStats) -> list[str]:
    """One line per actor the replay heard from: episodes received and the gaps in its sequence,
    so a lost episode is on the screen, not only a shortfall somewhere."""
    lines = []
    for actor_id in sorted(stats.actors):
        c = stats.actors[actor_id]
        extra = "".join(
            f", {n:,} {what}"
            for n, what in ((c.out_of_order, "out of order"), (c.sequence_restarts, "sequence restarts"))
            if n
        )
        lost = " (episodes lost in transport)" if c.gaps else ""
        # next_index is 0 only for the "*" bucket of ids beyond the replay's limit: no sequence.
        newest = f", newest: restarts {c.restarts}, index {c.next_index - 1:,}" if c.next_index else ""
        lines.append(f"received {actor_id}: {c.episodes:,} episodes, {c.gaps:,} gaps{lost}{extra}{newest}")
    return lines


def last_epoch_line(e: LearnerMetrics) -> str:
    """The learner's last epoch as `d2sr status` prints it: from the row metrics.csv holds too."""
    success = "n/a" if math.isnan(e.test_success) else f"{e.test_success:.2f}"
    return (
        f"epoch    {e.epoch}: test success {success} (distance {e.test_final_distance:.3f}), critic loss "
        f"{e.critic_loss:.4f}, mean Q {e.mean_q:.3f}, {e.updates_per_episode:.1f} updates an episode, "
        f"waited {e.wait_share:.0%} for batches"
    )


def status(cfg: OperatorConfig) -> int:
    keys = Keys(cfg.run)
    session = open_operator_session(cfg)
    try:
        tokens = discover(session, keys, cfg.timeout)
        if not tokens:
            print(f"run {cfg.run!r}: no service alive (waited {cfg.timeout:g} s; check --run and --connect)")
            return 1
        roles: dict[str, list[str]] = {}
        for role, ident in tokens:
            roles.setdefault(role, []).append(ident)
        lines = [f"run {cfg.run!r}: " + ", ".join(f"{len(ids)} {role}" for role, ids in roles.items()) + " alive"]

        first = _ask(session, keys.replay_stats, None, 2.0)
        t0 = time.monotonic()
        if first is not None:
            time.sleep(1.0)
            second = _ask(session, keys.replay_stats, None, 2.0)
            a = parse(ReplayStats, first)
            b = parse(ReplayStats, second) if second is not None else a
            dt = max(time.monotonic() - t0, 1e-6)
            rejected = sum(b.rejected.values())
            lines.append(
                f"replay   {b.transitions:,}/{b.capacity_transitions:,} transitions ({b.episodes:,} episodes), "
                f"{(b.inserted_transitions - a.inserted_transitions) / dt:,.0f} inserted/s, "
                f"{(b.sampled_transitions - a.sampled_transitions) / dt:,.0f} sampled/s "
                f"({(b.sampled_batches - a.sampled_batches) / dt:,.1f} batches/s, target "
                f"{b.updates_per_episode:g} an episode), "
                f"phase {phase_name(b.phase)} (epoch {b.phase_epoch}), method {b.method}/{b.dense_reward}, "
                f"{rejected:,} rejected{', inserts paused' if b.inserts_paused else ''}"
                + (f" (warm-up: {b.warmup_left:,} updates left)" if b.warmup_left else "")
            )
            lines.extend(received_lines(b))
        elif "replay" in roles:
            lines.append("replay   alive, but its stats did not answer")

        if "learner" in roles:
            payload = _ask(session, keys.control, ControlRequest(command="status").SerializeToString(), 3.0)
            if payload is not None:
                r = parse(ControlReply, payload)
                success = "n/a" if math.isnan(r.test_success) else f"{r.test_success:.2f}"
                lines.append(
                    f"learner  epoch {r.epoch}, {r.updates:,} updates, {r.env_steps:,} env steps, test success "
                    f"{success}, phase {phase_name(r.phase)}{' (switched)' if r.switched else ''}, "
                    f"weights v{r.weights_version}, {r.method} on {r.env_id}"
                    + (f", {r.service_restarts} service restart(s) in this run" if r.service_restarts else "")
                )
                if r.HasField("last_epoch"):
                    lines.append(last_epoch_line(r.last_epoch))
            else:
                lines.append("learner  alive, but control did not answer")

        statuses = []
        for reply in session.get(keys.all_actor_status, timeout=2.0):
            if reply.ok is not None:
                try:
                    statuses.append(parse(ActorStatus, reply.ok.payload.to_bytes()))
                except CodecError:
                    continue
        for s in sorted(statuses, key=lambda s: s.actor_id):
            lines.append(
                f"actor    {s.actor_id}: {s.steps_per_s:,.0f} steps/s, {s.episodes:,} episodes, "
                f"weights v{s.weights_version}, {s.restarts} restarts, {sum(s.rejected.values()):,} inputs rejected"
                f"{', paused' if s.paused else ''}"
            )
        if statuses:
            lines.append(f"actors   {sum(s.steps_per_s for s in statuses):,.0f} env steps/s in all")
        print("\n".join(lines))
        return 0
    finally:
        session.close()
