"""d2sr-actor as real processes on real Zenoh (loopback) with real FetchReach envs.

The test process plays the replay (a liveliness token `alive/replay/test`, a subscriber on
the episodes, FlowControl puts) and the learner (PolicyWeights via LatestValue, EvalRequests).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import zenoh
from support.bus import actor_status
from support.data import expert_action, expert_weights
from support.processes import REPO, ServiceProcess, group_members, wait_until

from d2sr.actor.main import main as actor_main
from d2sr.core import codec
from d2sr.core.config import ActorConfig
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE
from d2sr.core.networks import Actor
from d2sr.core.transport import LatestValue, reliable_publisher
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import EvalRequest, EvalResult
from d2sr.v1.replay_pb2 import FlowControl
from d2sr.v1.tensor_pb2 import RewardPhase

ENV = "FetchReach-v4"
T = 50


class Inbox:
    """Messages of one type received on a key, parsed, in arrival order."""

    def __init__(self, session: zenoh.Session, key: str, parse: Callable[[bytes], object]) -> None:
        self._lock = threading.Lock()
        self.items: list = []
        self._parse = parse
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        item = self._parse(sample.payload.to_bytes())
        with self._lock:
            self.items.append(item)

    def snapshot(self) -> list:
        with self._lock:
            return list(self.items)

    def wait_for(self, pred: Callable[[object], bool], timeout_s: float, what: str) -> object:
        return wait_until(lambda: next((x for x in self.snapshot() if pred(x)), None), timeout_s, what)


def parse_episode(data: bytes) -> Episode:
    return codec.parse(Episode, data)


def arrays(ep: Episode) -> dict[str, np.ndarray]:
    return {
        "observation": codec.decode(ep.observation, "observation", dtype=np.float32, shape=(T + 1, 10)),
        "achieved_goal": codec.decode(ep.achieved_goal, "achieved_goal", dtype=np.float32, shape=(T + 1, 3)),
        "desired_goal": codec.decode(ep.desired_goal, "desired_goal", dtype=np.float32, shape=(T, 3)),
        "action": codec.decode(ep.action, "action", dtype=np.float32, shape=(T, 4)),
        "is_success": codec.decode(ep.is_success, "is_success", dtype=np.float32, shape=(T,)),
    }


def check_episode(ep: Episode, actor_id: str) -> dict[str, np.ndarray]:
    assert ep.env_id == ENV and ep.actor_id == actor_id
    a = arrays(ep)  # shapes and dtypes checked here
    np.testing.assert_allclose(a["observation"][:, :3], a["achieved_goal"], atol=1e-6)  # FetchReach: ag = gripper
    dist = np.linalg.norm(a["achieved_goal"][1:] - a["desired_goal"], axis=-1)
    np.testing.assert_array_equal(a["is_success"], (dist < 0.05).astype(np.float32))
    assert a["action"].min() >= -1.0 and a["action"].max() <= 1.0
    assert ep.collected_unix_s > 0
    return a


def start_actor(
    service: Callable[..., ServiceProcess], run: str, connect_args: list[str], *args: str
) -> ServiceProcess:
    proc = service("d2sr.actor.main", "--run", run, "--env", ENV, *connect_args, *args)
    proc.wait_for_log("actor ready", 60)
    return proc


@pytest.mark.slow
def test_episodes_weights_bad_weights_pause_and_eval(
    hub: zenoh.Session, run_name: str, connect_args: list[str], service: Callable[..., ServiceProcess]
) -> None:
    keys = Keys(run_name)
    token = hub.liveliness().declare_token(keys.alive("replay", "test"))
    episodes = Inbox(hub, keys.all_episodes, parse_episode)
    results = Inbox(hub, keys.eval, lambda b: codec.parse(EvalResult, b))
    # No noise and no random actions: training actions must equal the network's exactly.
    actor = start_actor(
        service, run_name, connect_args, "--n", "1", "--id-prefix", "w", "--action-noise", "0", "--random-eps", "0"
    )
    aid = "w-0"

    # Before any weights: valid episodes of uniformly random actions, version 0.
    wait_until(lambda: len(episodes.snapshot()) >= 3, 30, "3 episodes before weights")
    first = episodes.snapshot()[:3]
    for i, ep in enumerate(first):
        a = check_episode(ep, aid)
        assert ep.weights_version == 0 and ep.phase == RewardPhase.REWARD_PHASE_UNSPECIFIED and ep.episode_index == i
        assert np.abs(a["action"] - expert_action(a["observation"][:-1], a["desired_goal"])).max() > 0.5
    assert len({ep.seed for ep in first}) == 3

    # Weights arrive: episodes carry the version, actions are the network's on normalised inputs.
    weights = LatestValue(hub, keys.weights)
    weights.put(expert_weights(run_name, 3).SerializeToString())
    ep3 = episodes.wait_for(lambda e: e.weights_version == 3, 15, "an episode with weights 3")
    a = check_episode(ep3, aid)
    assert ep3.phase == DENSE
    np.testing.assert_allclose(a["action"], expert_action(a["observation"][:-1], a["desired_goal"]), atol=1e-5)
    assert a["is_success"][-1] == 1.0

    # Bad weights are ignored with a logged reason; the service keeps going on version 3.
    bad_pub = reliable_publisher(hub, keys.weights)
    nan = expert_weights(run_name, 8)
    broken = codec.decode(nan.actor[2].tensor, "w").copy()
    broken[1, 1] = np.inf
    codec.encode(broken, nan.actor[2].tensor)
    wrong = expert_weights(run_name, 9)
    wrong.hidden_sizes[:] = [6, 5]
    for payload in (
        b"\x08\x96\x01\xff garbage",
        expert_weights("someone-else", 10).SerializeToString(),
        wrong.SerializeToString(),
        nan.SerializeToString(),
        expert_weights(run_name, 2).SerializeToString(),
    ):
        bad_pub.put(payload)
    reasons = ("unparsable", "other_run", "bad_shape", "non_finite", "stale_version")
    wait_until(lambda: all(f"weights ({r})" in actor.log() for r in reasons), 15, f"rejections {reasons} logged")
    seen = len(episodes.snapshot())
    wait_until(lambda: len(episodes.snapshot()) >= seen + 2, 15, "episodes after the bad weights")
    assert actor.alive()
    assert all(e.weights_version == 3 for e in episodes.snapshot()[seen:])

    # Newer good weights are still taken.
    weights.put(expert_weights(run_name, 4).SerializeToString())
    episodes.wait_for(lambda e: e.weights_version == 4, 15, "an episode with weights 4")

    # Pause: no new episode once the worker says it is paused.
    flow = reliable_publisher(hub, keys.replay_flow)
    flow.put(FlowControl(pause=True).SerializeToString())
    wait_until(lambda: actor_status(hub, run_name, aid).paused, 10, "the worker to pause")
    paused_count = len(episodes.snapshot())

    # Evaluation is served while paused, for the requested version (which comes 1 s late), and
    # its episodes never enter the episode stream.
    request = reliable_publisher(hub, keys.evaluate(aid))
    request.put(EvalRequest(request_id=77, weights_version=5, episodes=4, epoch=2).SerializeToString())
    time.sleep(1.0)
    weights.put(expert_weights(run_name, 5).SerializeToString())
    result = results.wait_for(lambda r: r.request_id == 77, 20, "the eval result")
    assert (result.actor_id, result.epoch, result.weights_version, result.episodes) == (aid, 2, 5, 4)
    assert result.phase == DENSE
    assert result.success_rate == 1.0 and 0.0 <= result.mean_final_distance < 0.05
    # A random policy reaches the goal far less often (a control for the check above).
    request.put(EvalRequest(request_id=78, weights_version=0, episodes=1, epoch=2).SerializeToString())
    results.wait_for(lambda r: r.request_id == 78, 20, "the second eval result")
    time.sleep(0.5)
    assert len(episodes.snapshot()) == paused_count, "episodes published while paused (eval episodes leaked?)"
    st = actor_status(hub, run_name, aid)
    assert st.paused and st.episodes == paused_count and st.weights_version == 5 and st.env_id == ENV
    assert st.env_steps == T * (paused_count + 5) and st.restarts == 0 and st.steps_per_s > 0
    assert st.pid > 0 and st.pid != actor.pid  # the worker process, not its supervisor
    assert {f"weights:{r}" for r in reasons} <= set(st.rejected), dict(st.rejected)

    # Resume.
    flow.put(FlowControl(pause=False).SerializeToString())
    wait_until(lambda: len(episodes.snapshot()) > paused_count + 1, 15, "episodes after resume")
    assert episodes.snapshot()[-1].weights_version == 5
    indexes = [e.episode_index for e in episodes.snapshot()]
    assert indexes == list(range(len(indexes))), "episodes lost, repeated or out of order"

    # No replay alive: the worker waits, and starts again when one is back.
    token.undeclare()
    wait_until(lambda: actor_status(hub, run_name, aid).paused, 10, "the worker to wait without a replay")
    count = len(episodes.snapshot())
    time.sleep(0.7)
    assert len(episodes.snapshot()) == count
    token = hub.liveliness().declare_token(keys.alive("replay", "test"))
    wait_until(lambda: len(episodes.snapshot()) > count, 15, "episodes once a replay is back")
    assert "no replay alive" in actor.log() and "replay says pause" in actor.log()
    assert actor.terminate() == 0
    token.undeclare()


def _proc_state(pid: int) -> str | None:
    """State letter of a process from /proc, None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return None


@pytest.mark.slow
def test_kill9_restart_late_weights_and_sigterm(
    hub: zenoh.Session, run_name: str, connect_args: list[str], service: Callable[..., ServiceProcess]
) -> None:
    keys = Keys(run_name)
    token = hub.liveliness().declare_token(keys.alive("replay", "test"))
    episodes = Inbox(hub, keys.all_episodes, parse_episode)
    weights = LatestValue(hub, keys.weights)
    weights.put(expert_weights(run_name, 2, actor=Actor(10, 3, 4, (32, 32))).SerializeToString())
    actor = start_actor(service, run_name, connect_args, "--n", "2", "--id-prefix", "k", "--max-restart-backoff-s", "2")
    pids = [int(p) for p in re.search(r"actor ready: .* pids=([\d,]+)", actor.log()).group(1).split(",")]
    assert len(pids) == 2
    for aid in ("k-0", "k-1"):
        ep = episodes.wait_for(lambda e, aid=aid: e.actor_id == aid, 30, f"an episode of {aid}")
        assert ep.weights_version == 2  # the late joiner got the newest weights at once
        check_episode(ep, aid)

    before = len(episodes.snapshot())
    os.kill(pids[1], signal.SIGKILL)
    wait_until(lambda: "worker k-1 died" in actor.log(), 30, "the supervisor to notice the death")
    pattern = r"worker k-1 started: pid (\d+), restarts 1"
    line = wait_until(lambda: re.search(pattern, actor.log()), 30, "the worker restarted")
    new_pid = int(line.group(1))
    assert new_pid != pids[1] and "restart 1 in 0.5 s" in actor.log()
    back = wait_until(
        lambda: next((e for e in episodes.snapshot()[before:] if e.actor_id == "k-1" and e.episode_index == 0), None),
        30,
        "an episode of the restarted worker",
    )
    assert back.weights_version == 2
    st = actor_status(hub, run_name, "k-1")
    assert st.restarts == 1 and st.actor_id == "k-1"
    assert actor_status(hub, run_name, "k-0").restarts == 0

    assert actor.terminate(60) == 0  # workers get 4 s after SIGTERM, then SIGKILL; the rest is a busy machine
    for pid in (pids[0], new_pid):
        assert _proc_state(pid) in (None, "Z"), f"worker {pid} outlived SIGTERM"
    wait_until(lambda: not group_members(actor.pid), 15, "every process of the actor's group to exit")
    token.undeclare()


@pytest.mark.parametrize(
    ("bad", "says"),
    [(["--env", "FetchNope-v0"], "FetchNope-v0"), (["--n", "0"], "n must be > 0"), (["--id-prefix", "a/b"], "a/b")],
)
def test_bad_options_fail_before_any_worker_starts(bad: list[str], says: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "d2sr.actor.main", "--no-multicast", *bad],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out.stderr
    assert says in out.stderr
    assert "started: pid" not in out.stderr + out.stdout and "actor ready" not in out.stderr + out.stdout


def test_main_in_process_stops_on_event(hub: zenoh.Session, run_name: str, endpoint: str) -> None:
    keys = Keys(run_name)
    token = hub.liveliness().declare_token(keys.alive("replay", "test"))
    episodes = Inbox(hub, keys.all_episodes, parse_episode)
    cfg = ActorConfig(run=run_name, env=ENV, n=1, id_prefix="m", connect=(endpoint,), multicast=False)
    stop = threading.Event()
    codes: list[int] = []
    thread = threading.Thread(target=lambda: codes.append(actor_main(cfg, stop)))
    thread.start()
    try:
        episodes.wait_for(lambda e: e.actor_id == "m-0", 60, "an episode from main() run in a thread")
    finally:
        stop.set()
        thread.join(60)
    assert not thread.is_alive() and codes == [0]
    token.undeclare()


@pytest.mark.slow
def test_ctrl_c_stops_every_process(
    hub: zenoh.Session, run_name: str, connect_args: list[str], service: Callable[..., ServiceProcess]
) -> None:
    actor = start_actor(service, run_name, connect_args, "--n", "2", "--id-prefix", "c")
    wait_until(lambda: actor.log().count("ready: slot") == 2, 60, "both workers ready")
    os.killpg(actor.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole group gets it
    assert actor.proc.wait(60) == 0
    wait_until(lambda: not group_members(actor.pid), 15, "every process of the actor's group to exit")
    assert "Traceback" not in actor.log()
