"""`d2sr evaluate` on a FetchReach-v4 run trained by the real `d2sr train` (real processes,
real MuJoCo): agreement with the learner's own test, the JSON outputs, a rendered GIF, and
every error that must stop it (exit 2, one clear line) before any episode runs. Then the
shipped policy.pt (the same numbers as its checkpoint, read with weights_only=True, under
1 MB) and the zero and random floors, checked against the envs' own resets."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
from functools import partial
from pathlib import Path

import gymnasium as gym
import gymnasium_robotics
import imageio.v3 as iio
import numpy as np
import pytest
import torch
import yaml
from support.data import fake_run
from support.processes import free_port, run_d2sr

from d2sr.actor.policy import Exploration, explore
from d2sr.cli.evaluate import cli
from d2sr.core import checkpoint
from d2sr.core.config import ActorConfig
from d2sr.core.envs import ENVS
from d2sr.core.run_dir import POLICY_FILE
from d2sr.core.shipped_policy import ShippedPolicyError, load_policy, save_policy
from d2sr.evaluation.episodes import episode_seeds, wilson_interval
from d2sr.evaluation.rendering import VIDEO_FPS, write_video

# Solves FetchReach in 3 epochs of 10 episodes (test success 1.0 from epoch 2 here), in ~35 s.
SMALL = """
[learner]
episodes_per_epoch = 10
eval_episodes = 10
hidden_sizes = [64, 64]
[replay]
min_size_to_sample = 500
"""
KEYS = {
    "episodes",
    "successes",
    "success_rate",
    "ci95",
    "mean_final_distance",
    "env_id",
    "policy",
    "method",
    "epoch",
    "env_steps",
    "evaluation_seed",
    "run_seed",
    "obs_noise",
}


d2sr = partial(run_d2sr, timeout=180)


def _logs(run_dir: Path) -> str:
    return "".join(f"\n--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((run_dir / "logs").glob("*.log")))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One 3-epoch FetchReach run (sparse reward: no switch to wait for)."""
    root = tmp_path_factory.mktemp("evaluate")
    settings = root / "small.toml"
    settings.write_text(SMALL)
    hub = f"tcp/127.0.0.1:{free_port()}"
    result = d2sr(
        "train", "--env", "FetchReach-v4", "--method", "sparse", "--profile", "cpu", "--actors", "1",
        "--no-multicast", "--hub", hub, "--config", str(settings), "--run", "reach", "--runs-dir", str(root),
        "--epochs", "3", timeout=240,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr + _logs(root / "reach")
    return root / "reach"


def learner_last_test(run_dir: Path) -> tuple[float, int, int]:
    """(test success, its episodes, env steps) of the learner's last epoch in metrics.csv."""
    with open(run_dir / "metrics.csv", newline="") as f:
        last = list(csv.DictReader(f))[-1]
    episodes = yaml.safe_load((run_dir / "config.yaml").read_text())["learner"]["eval_episodes"]
    return float(last["test_success"]), int(episodes), int(last["env_steps"])


def test_wilson_interval_known_values() -> None:
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-4)
    assert wilson_interval(50, 100) == pytest.approx((0.40383, 0.59617), abs=1e-4)
    assert wilson_interval(81, 263) == pytest.approx((0.25529, 0.36621), abs=1e-4)


def test_episode_seeds_are_fresh_distinct_and_reproducible() -> None:
    seeds = episode_seeds(0, 1000)
    assert len(set(seeds)) == 1000
    # Workers draw training and test seeds from [0, 2**31): these can never be one of them.
    assert all(2**31 <= s < 2**32 for s in seeds)
    assert episode_seeds(0, 1000) == seeds and episode_seeds(0, 10) == seeds[:10]
    assert not set(episode_seeds(1, 1000)) & set(seeds)


def test_mp4_is_h264_yuv420p(tmp_path: Path) -> None:
    frames = [np.full((240, 320, 3), i * 8, np.uint8) for i in range(30)]
    path = tmp_path / "v.mp4"
    write_video(path, frames)
    meta = iio.immeta(path)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p") and meta["fps"] == VIDEO_FPS
    assert iio.imread(path).shape == (30, 240, 320, 3)


@pytest.mark.slow
def test_agrees_with_the_learners_last_test(run_dir: Path, tmp_path: Path) -> None:
    result = d2sr("evaluate", str(run_dir), "--episodes", "40", "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert json.loads((run_dir / "evaluation.json").read_text()) == data
    assert set(data) == KEYS
    success, test_episodes, env_steps = learner_last_test(run_dir)
    assert data["env_id"] == "FetchReach-v4" and data["method"] == "sparse" and data["evaluation_seed"] == 0
    assert data["policy"] == "checkpoint" and data["run_seed"] == 0  # the run's own, apart from the episodes'
    assert data["epoch"] == 3 and data["env_steps"] == env_steps and data["episodes"] == 40
    assert data["success_rate"] == data["successes"] / 40
    low, high = data["ci95"]
    assert low <= data["success_rate"] <= high and (low, high) == pytest.approx(wilson_interval(data["successes"], 40))
    assert 0.0 < data["mean_final_distance"] < 0.5 and math.isfinite(data["mean_final_distance"])
    # The same policy on other episodes: both 95 % intervals must overlap.
    learner_low, learner_high = wilson_interval(round(success * test_episodes), test_episodes)
    assert low <= learner_high and learner_low <= high, (data, success, test_episodes)
    if success == 1.0:  # solved: a solved reach should hardly miss on fresh goals
        assert data["success_rate"] >= 0.8, data

    # The same seed gives the same episodes; --out moves the file and leaves evaluation.json be.
    other = tmp_path / "other.json"
    before = (run_dir / "evaluation.json").read_text()
    again = d2sr("evaluate", str(run_dir), "--episodes", "40", "--out", str(other))
    assert again.returncode == 0, again.stderr
    assert json.loads(other.read_text()) == data
    assert (run_dir / "evaluation.json").read_text() == before
    assert "success" in again.stdout and "95% CI" in again.stdout and str(other) in again.stdout
    assert len(again.stdout.strip().splitlines()) == 2


@pytest.mark.slow
def test_video_gif_frames_decode(run_dir: Path, tmp_path: Path) -> None:
    gif = tmp_path / "x.gif"
    result = d2sr("evaluate", str(run_dir), "--episodes", "2", "--video", str(gif), "--video-episodes", "1",
                  "--out", str(tmp_path / "e.json"))  # fmt: skip
    assert result.returncode == 0, result.stderr
    frames = iio.imread(gif)
    assert frames.shape == (51, 240, 320, 3)  # the reset frame and one per step of the 50-step episode
    assert frames.std() > 10  # a scene, not a blank frame
    assert iio.immeta(gif)["loop"] == 0
    assert json.loads((tmp_path / "e.json").read_text())["episodes"] == 2


@pytest.mark.slow
def test_missing_gl_backend_fails_before_any_episode(run_dir: Path, tmp_path: Path) -> None:
    result = d2sr("evaluate", str(run_dir), "--video", str(tmp_path / "x.gif"), "--out", str(tmp_path / "e.json"),
                  env={**os.environ, "MUJOCO_GL": "bogus"})  # fmt: skip
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()[-1]
    assert error.startswith("d2sr evaluate: error: cannot render with MUJOCO_GL=bogus") and "MUJOCO_GL=egl" in error
    assert not (tmp_path / "x.gif").exists()


def test_help_lists_examples_and_how_seeds_are_chosen() -> None:
    result = d2sr("evaluate", "--help")
    assert result.returncode == 0 and "Examples" in result.stdout and "2**31" in result.stdout
    assert "--connect" not in result.stdout  # no Zenoh here
    assert "evaluate" in d2sr("--help").stdout


def _fails(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("d2sr evaluate: error:") and message in err[-1], err


@pytest.mark.slow
def test_errors_exit_2_with_one_line(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _fails([str(tmp_path)], "neither checkpoint.pt nor policy.pt there (not a d2sr run directory)", capsys)
    _fails([str(run_dir), "--episodes", "0"], "--episodes must be > 0", capsys)
    _fails([str(run_dir), "--video", str(tmp_path / "x.avi")], "must end in .gif or .mp4", capsys)
    _fails(
        [str(run_dir), "--env", "FetchPush-v4", "--out", str(tmp_path / "e.json")],
        "the checkpoint is of FetchReach-v4, not --env FetchPush-v4",
        capsys,
    )
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    shutil.copy(run_dir / "config.yaml", corrupt / "config.yaml")
    (corrupt / "checkpoint.pt").write_bytes((run_dir / "checkpoint.pt").read_bytes()[:4096])
    _fails([str(corrupt)], "corrupt checkpoint", capsys)
    (corrupt / "checkpoint.pt").write_bytes(b"not a checkpoint")
    _fails([str(corrupt)], "corrupt checkpoint", capsys)
    assert not (corrupt / "evaluation.json").exists() and not (tmp_path / "x.avi").exists()


# -- the shipped policy --------------------------------------------------------------------


def _json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict:
    cli([*argv, "--json"])
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_policy_file_is_plain_small_and_reads_back(tmp_path: Path) -> None:
    run = fake_run(tmp_path / "push", "FetchPush-v4")
    path = save_policy(run)
    size = path.stat().st_size
    print(
        f"policy.pt of a 3 x 256 FetchPush actor: {size:,} bytes (checkpoint.pt here: {checkpoint.path_in(run).stat().st_size:,})"
    )
    assert path == run / POLICY_FILE and size < 1_000_000
    assert not [p for p in run.iterdir() if p.name.startswith(".")]  # no temporary file left
    data = torch.load(path, weights_only=True)  # plain tensors and Python values only
    assert data["kind"] == "d2sr-policy" and data["format"] == 1
    assert data["env_id"] == "FetchPush-v4" and data["method"] == "d2sr" and data["hidden_sizes"] == [256, 256, 256]
    assert data["epoch"] == 7 and data["env_steps"] == 17500 and data["obs_noise"] == 0.0
    assert set(data["obs_norm"]) == {"mean", "std", "count", "clip"} and data["obs_norm"]["count"] == 1000
    policy = load_policy(path)
    state = checkpoint.load(checkpoint.path_in(run))
    assert list(policy.actor) == list(state["td3"]["actor"])
    assert all(torch.equal(policy.actor[k], v) for k, v in state["td3"]["actor"].items())


def test_shipped_policy_evaluates_as_its_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = fake_run(tmp_path / "reach", obs_noise=0.002)
    from_checkpoint = _json([str(run), "--episodes", "12", "--ship"], capsys)
    assert from_checkpoint["policy"] == "checkpoint" and (run / POLICY_FILE).is_file()
    assert from_checkpoint["successes"] >= 6, from_checkpoint  # the expert reaches: episodes worth comparing
    only_policy = tmp_path / "shipped"
    only_policy.mkdir()
    shutil.copy(run / POLICY_FILE, only_policy / POLICY_FILE)
    with_config = tmp_path / "shipped-with-config"
    with_config.mkdir()
    shutil.copy(run / POLICY_FILE, with_config / POLICY_FILE)
    shutil.copy(run / "config.yaml", with_config / "config.yaml")
    for shipped_dir in (only_policy, with_config):
        shipped = _json([str(shipped_dir), "--episodes", "12"], capsys)
        assert shipped == {**from_checkpoint, "policy": "shipped"}  # the obs noise travels in policy.pt
        assert json.loads((shipped_dir / "evaluation.json").read_text()) == shipped
    # Both files in one run: the checkpoint by default, policy.pt on request; same numbers.
    assert _json([str(run), "--episodes", "12", "--policy", "shipped", "--overwrite"], capsys) == {
        **from_checkpoint,
        "policy": "shipped",
    }
    assert _json([str(run), "--episodes", "12", "--overwrite"], capsys)["policy"] == "checkpoint"
    cli([str(only_policy), "--episodes", "2", "--overwrite"])
    out = capsys.readouterr().out
    assert "FetchReach-v4 d2sr, epoch 7 (17,500 env steps), policy.pt: success" in out


def _write(path: Path, data: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(data, path)
    return path


def test_corrupt_or_foreign_policy_files_fail_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = torch.load(save_policy(fake_run(tmp_path / "run")), weights_only=True)
    cases = [
        (
            "truncated",
            (tmp_path / "run" / POLICY_FILE).read_bytes()[:2000],
            "not a d2sr policy file, torch.load(weights_only=True) cannot read it",
        ),
        ("foreign", {"weight": torch.zeros(3)}, "not a d2sr policy file (no kind 'd2sr-policy')"),
        ("pickled", {"kind": "d2sr-policy", "array": np.zeros(3)}, "cannot read it"),  # weights_only refuses numpy
        ("newer", {**good, "format": 2}, "policy file format 2, this d2sr reads format 1 only"),
        ("missing", {k: v for k, v in good.items() if k != "goal_norm"}, "corrupt policy file, missing goal_norm"),
        ("shapes", {**good, "hidden_sizes": [7, 7]}, "corrupt policy file (ValueError: actor parameters"),
        ("nan", {**good, "actor": {k: v * float("nan") for k, v in good["actor"].items()}}, "corrupt policy file"),
        ("std", {**good, "goal_norm": {**good["goal_norm"], "std": torch.zeros(3)}}, "corrupt policy file"),
    ]
    for name, data, message in cases:
        path = tmp_path / name / POLICY_FILE
        if isinstance(data, bytes):
            path.parent.mkdir()
            path.write_bytes(data)
        else:
            _write(path, data)
        _fails([str(path.parent)], message, capsys)
        _fails([str(path.parent)], str(path), capsys)
        assert not (path.parent / "evaluation.json").exists()
        if name in ("truncated", "foreign", "newer", "missing"):
            with pytest.raises(ShippedPolicyError, match="policy file"):
                load_policy(path)
    _fails(
        [str(tmp_path / "run"), "--policy", "shipped", "--env", "FetchPush-v4"],
        "the policy file is of FetchReach-v4, not --env FetchPush-v4",
        capsys,
    )


def test_bad_combinations_fail_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "e.json"
    run = fake_run(tmp_path / "run")
    only_policy = tmp_path / "shipped"
    only_policy.mkdir()
    save_policy(run).rename(only_policy / POLICY_FILE)
    _fails(["--policy", "zero", "--out", str(out)], "--policy zero needs --env ENV (one of FetchReach-v4", capsys)
    _fails([str(run), "--policy", "random", "--env", "FetchReach-v4"], "--policy random takes no run directory", capsys)
    _fails(["--policy", "zero", "--env", "FetchPush-v4", "--ship"], "not with --policy zero", capsys)
    _fails([], "give a run directory: d2sr evaluate RUN_DIR (or --policy zero|random --env ENV", capsys)
    _fails([str(run), "--policy", "shipped"], f"{run}: no policy.pt (write it with d2sr evaluate {run} --ship)", capsys)
    _fails([str(only_policy), "--policy", "checkpoint"], "no checkpoint.pt (not a d2sr run directory)", capsys)
    _fails([str(only_policy), "--ship"], f"not possible, {only_policy} has no checkpoint.pt", capsys)
    _fails([str(only_policy), "--policy", "shipped", "--ship"], "not possible, --policy shipped", capsys)
    _fails(["--policy", "zero", "--env", "FetchPush-v4", "--episodes", "0"], "--episodes must be > 0", capsys)
    assert not out.exists() and not (run / POLICY_FILE).exists() and not (only_policy / "evaluation.json").exists()


# -- the floor: zero and random actions ----------------------------------------------------


def initial_distances(env_id: str, seeds: list[int]) -> np.ndarray:
    """||achieved goal - desired goal|| right after each seed's reset, from the env itself."""
    gym.register_envs(gymnasium_robotics)
    env = gym.make(env_id)
    try:
        return np.array(
            [np.linalg.norm(o["achieved_goal"] - o["desired_goal"]) for o, _ in (env.reset(seed=s) for s in seeds)]
        )
    finally:
        env.close()


def test_zero_policy_succeeds_where_the_object_starts_at_the_goal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    n = 60
    out = tmp_path / "zero.json"
    data = _json(["--policy", "zero", "--env", "FetchPush-v4", "--episodes", str(n), "--out", str(out)], capsys)
    assert json.loads(out.read_text()) == data and set(data) == KEYS
    assert data["policy"] == "zero" and data["env_id"] == "FetchPush-v4" and data["episodes"] == n
    assert data["method"] is None and data["epoch"] is None and data["env_steps"] is None
    start = initial_distances("FetchPush-v4", episode_seeds(0, n))
    solved = int((start < ENVS["FetchPush-v4"].distance_threshold).sum())
    assert 0 < solved < n  # the sample holds both kinds of episode
    # Doing nothing leaves the object where it started: success iff it started within 5 cm.
    assert data["successes"] == solved, (data, sorted(start)[:8])
    assert data["mean_final_distance"] == pytest.approx(float(start.mean()), abs=1e-3)


def test_random_policy_is_reproducible_for_a_seed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--policy", "random", "--env", "FetchReach-v4", "--episodes", "6"]
    first = _json([*argv, "--seed", "3"], capsys)
    assert first["policy"] == "random" and first["evaluation_seed"] == 3 and first["run_seed"] is None
    assert _json([*argv, "--seed", "3"], capsys) == first
    assert _json([*argv, "--seed", "4"], capsys)["mean_final_distance"] != first["mean_final_distance"]
    zero = _json(["--policy", "zero", "--env", "FetchReach-v4", "--episodes", "6", "--seed", "3"], capsys)
    assert zero["mean_final_distance"] != first["mean_final_distance"]  # it does move the arm
    assert not list(tmp_path.iterdir()) and not Path("evaluation.json").exists()  # no --out: nothing written
    cli([*argv, "--seed", "3"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("FetchReach-v4 random policy: success"), lines


@pytest.mark.slow
def test_shipped_policy_of_a_real_run(run_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "reach"
    run.mkdir()
    for name in ("checkpoint.pt", "config.yaml"):
        shutil.copy(run_dir / name, run / name)
    result = d2sr("evaluate", str(run), "--episodes", "20", "--ship")
    assert result.returncode == 0, result.stderr
    assert f"wrote {run / 'evaluation.json'} and {run / POLICY_FILE}" in result.stdout
    policy = run / POLICY_FILE
    print(f"policy.pt of the 64 x 64 FetchReach run: {policy.stat().st_size:,} bytes")
    assert policy.stat().st_size < 1_000_000 and torch.load(policy, weights_only=True)["epoch"] == 3
    from_checkpoint = json.loads((run / "evaluation.json").read_text())
    shipped_dir = tmp_path / "shipped"
    shipped_dir.mkdir()
    shutil.copy(policy, shipped_dir / POLICY_FILE)
    again = d2sr("evaluate", str(shipped_dir), "--episodes", "20", "--json")
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout) == {
        **from_checkpoint,
        "policy": "shipped",
        "run_seed": None,
    }  # no config.yaml beside it


def test_the_python_api_loads_predicts_and_evaluates_as_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import d2sr

    run = fake_run(tmp_path / "reach")
    out = tmp_path / "cli.json"
    from_cli = _json([str(run), "--episodes", "8", "--seed", "2", "--ship", "--out", str(out)], capsys)
    for where, source in ((run, "checkpoint"), (run / "checkpoint.pt", "checkpoint"), (run / POLICY_FILE, "shipped")):
        policy = d2sr.load_policy(where)
        assert (policy.env_id, policy.method, policy.epoch, policy.env_steps) == ("FetchReach-v4", "d2sr", 7, 17500)
        assert d2sr.evaluate(policy, "FetchReach-v4", episodes=8, seed=2) == {**from_cli, "policy": source}
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt", "config.yaml", POLICY_FILE]  # nothing written

    # One episode with the loaded policy, as Stable-Baselines3's predict is called.
    policy = d2sr.load_policy(run)
    env = gym.make(policy.env_id)
    obs, _ = env.reset(seed=1)
    for _ in range(50):
        action, state = policy.predict(obs, deterministic=True)
        assert action.shape == (4,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1) and state is None
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert info["is_success"] == 1.0  # the expert reaches its goal
    assert np.array_equal(policy.predict(obs)[0], policy.predict(obs)[0])  # deterministic by default
    explored = [policy.predict(obs, deterministic=False)[0] for _ in range(5)]
    assert any(not np.array_equal(a, policy.predict(obs)[0]) for a in explored)
    env.close()

    with pytest.raises(d2sr.PolicyError, match="no such file or directory"):
        d2sr.load_policy(tmp_path / "nothing.pt")
    with pytest.raises(d2sr.PolicyError, match="neither checkpoint.pt nor policy.pt"):
        d2sr.load_policy(tmp_path)
    with pytest.raises(d2sr.PolicyError, match="of FetchReach-v4, not FetchPush-v4"):
        d2sr.evaluate(policy, "FetchPush-v4")
    assert set(d2sr.__all__) == {"PolicyError", "TrainedPolicy", "__version__", "evaluate", "load_policy"}
    assert (Path(d2sr.__file__).parent / "py.typed").is_file()


# -- predict, as a Stable-Baselines3 user calls it -----------------------------------------


def test_predict_takes_one_observation_or_a_batch_and_returns_actions_and_state(tmp_path: Path) -> None:
    import d2sr

    policy = d2sr.load_policy(fake_run(tmp_path / "reach"))
    envs = gym.make_vec("FetchReach-v4", num_envs=3)
    try:
        batch, _ = envs.reset(seed=1)
    finally:
        envs.close()
    rows = [{key: value[i] for key, value in batch.items()} for i in range(3)]
    one_by_one = np.stack([policy.predict(row, deterministic=True)[0] for row in rows])
    actions, state = policy.predict(batch, deterministic=True)  # a vector env's observations
    assert actions.shape == (3, 4) and actions.dtype == np.float32 and state is None
    np.testing.assert_allclose(actions, one_by_one, atol=1e-6)  # a batch acts as its rows one by one
    stacked = {key: np.stack([rows[0][key], rows[2][key]]) for key in ("observation", "desired_goal")}
    np.testing.assert_allclose(policy.predict(stacked)[0], one_by_one[[0, 2]], atol=1e-6)
    empty = {"observation": np.zeros((0, 10)), "desired_goal": np.zeros((0, 3))}
    assert policy.predict(empty)[0].shape == (0, 4)
    # SB3's other arguments: a recurrent state comes back as given; episode_start is taken.
    hidden = (np.ones((1, 8)),)
    action, back = policy.predict(rows[0], hidden, np.array([True]), deterministic=True)
    assert back is hidden and np.array_equal(action, one_by_one[0])


def test_predict_explores_as_the_actors_do_and_a_batch_row_by_row(tmp_path: Path) -> None:
    import d2sr

    run = fake_run(tmp_path / "reach")
    obs = {"observation": np.linspace(0.5, 1.5, 10), "desired_goal": np.array([1.3, 0.7, 0.5])}
    mean = d2sr.load_policy(run).predict(obs)[0]
    rng, exploration = np.random.default_rng(5), Exploration.of(ActorConfig())
    steps = [explore(mean, exploration, rng) for _ in range(64)]  # an actor's 64 training steps
    policy = d2sr.load_policy(run, seed=5)
    for step in steps[:4]:
        assert np.array_equal(policy.predict(obs, deterministic=False)[0], step)
    batch = {key: np.stack([value] * 64) for key, value in obs.items()}
    explored, _ = d2sr.load_policy(run, seed=5).predict(batch, deterministic=False)
    assert explored.shape == (64, 4) and explored.dtype == np.float32 and np.all(np.abs(explored) <= 1)
    np.testing.assert_allclose(explored, np.stack(steps), atol=1e-6)  # each row its own draw, as 64 steps
    assert len({row.tobytes() for row in explored}) == 64


def test_predict_says_which_shapes_it_takes(tmp_path: Path) -> None:
    import d2sr

    policy = d2sr.load_policy(fake_run(tmp_path / "reach"))
    obs = {"observation": np.zeros(10), "desired_goal": np.zeros(3)}
    takes = (
        "predict: a FetchReach-v4 policy takes a dict with 'observation' (10,) and 'desired_goal' (3,), "
        "or a batch of them, (B, 10) and (B, 3); got "
    )
    cases = [
        (np.zeros(13), "an array of shape (13,)"),  # observation and goal flattened into one array
        ({"observation": np.zeros(10)}, "a dict without 'desired_goal'"),
        ({"obs": np.zeros(10)}, "a dict without 'observation' and 'desired_goal'"),
        ({"observation": np.zeros(3), "desired_goal": np.zeros(3)}, "(3,) and (3,)"),
        ({"observation": np.zeros((2, 10)), "desired_goal": np.zeros((3, 3))}, "(2, 10) and (3, 3)"),
        ({"observation": np.zeros((2, 10)), "desired_goal": np.zeros(3)}, "(2, 10) and (3,)"),
        ({"observation": np.zeros((1, 2, 10)), "desired_goal": np.zeros((1, 2, 3))}, "(1, 2, 10) and (1, 2, 3)"),
        ({"observation": ["x"] * 10, "desired_goal": np.zeros(3)}, "values that are not arrays of numbers"),
        ([obs, obs], "a list (a batch is one dict of stacked arrays)"),
        (None, "a NoneType"),
    ]
    for observation, got in cases:
        with pytest.raises(d2sr.PolicyError) as err:
            policy.predict(observation)  # type: ignore[arg-type]
        assert str(err.value) == takes + got


# -- what evaluate reads and writes ----------------------------------------------------------


def test_an_evaluation_never_replaces_another_unasked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = fake_run(tmp_path / "reach")
    result = run / "evaluation.json"
    shipped = _json([str(run), "--episodes", "6", "--ship"], capsys)  # as the experiment runner evaluates a run
    assert json.loads(result.read_text()) == shipped
    before = result.read_bytes(), result.stat().st_mtime_ns
    held = f"6 episodes, seed 0, success {shipped['success_rate']:.3f}"
    refused = f"{result} exists ({held}): --out FILE writes this evaluation elsewhere, --overwrite replaces it"
    _fails([str(run), "--episodes", "2"], refused, capsys)
    _fails([str(run / POLICY_FILE), "--episodes", "2", "--seed", "1"], refused, capsys)  # the same run, the same file
    check = tmp_path / "check.json"
    assert _json([str(run), "--episodes", "2", "--out", str(check)], capsys) == json.loads(check.read_text())
    _fails([str(run), "--episodes", "3", "--out", str(check)], f"{check} exists (2 episodes, seed 0", capsys)
    assert (result.read_bytes(), result.stat().st_mtime_ns) == before  # the run's result, untouched
    assert json.loads(check.read_text())["episodes"] == 2
    replaced = _json([str(run), "--episodes", "2", "--overwrite"], capsys)
    assert json.loads(result.read_text()) == replaced and replaced["episodes"] == 2


def test_evaluate_takes_every_file_load_policy_takes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import d2sr

    run = fake_run(tmp_path / "reach")
    (run / "config.yaml").write_text(yaml.safe_dump({"train": {"seed": 3}, "actor": {"obs_noise": 0.0}}))
    argv = ["--episodes", "2", "--seed", "1"]
    from_dir = _json([str(run), *argv, "--ship", "--out", str(tmp_path / "dir.json")], capsys)
    assert from_dir["policy"] == "checkpoint" and from_dir["run_seed"] == 3
    loose = tmp_path / "elsewhere" / "reach-policy.pt"
    loose.parent.mkdir()
    shutil.copy(run / POLICY_FILE, loose)
    cases = [
        (run / "checkpoint.pt", {"policy": "checkpoint"}),
        (run / POLICY_FILE, {"policy": "shipped"}),
        (loose, {"policy": "shipped", "run_seed": None}),  # no run beside it
    ]
    for path, differs in cases:
        result = _json([str(path), *argv, "--out", str(tmp_path / f"{path.name}.json")], capsys)
        assert result == {**from_dir, **differs}, path
        assert d2sr.evaluate(d2sr.load_policy(path), episodes=2, seed=1) == result  # one loader for both
    # Without --out a run's file writes its run's evaluation.json; a loose policy file, nothing.
    assert _json([str(run / POLICY_FILE), *argv], capsys) == json.loads((run / "evaluation.json").read_text())
    _json([str(loose), *argv], capsys)
    assert list(loose.parent.iterdir()) == [loose]
    # --ship from a checkpoint.pt writes policy.pt beside it; a policy file has no checkpoint to ship.
    (run / POLICY_FILE).unlink()
    _json([str(run / "checkpoint.pt"), *argv, "--ship", "--out", str(tmp_path / "ship.json")], capsys)
    assert torch.load(run / POLICY_FILE, weights_only=True)["epoch"] == 7
    _fails([str(run / POLICY_FILE), "--ship"], f"not possible, {run / POLICY_FILE} is a policy file", capsys)
    _fails(
        [str(run / "checkpoint.pt"), "--policy", "shipped"],
        f"--policy shipped picks a file of a run directory: not with the file {run / 'checkpoint.pt'}",
        capsys,
    )
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run / "checkpoint.pt", bare / "checkpoint.pt")
    _fails([str(bare / "checkpoint.pt")], f"{bare}: no config.yaml (not a d2sr run directory)", capsys)
    with pytest.raises(d2sr.PolicyError, match=re.escape(f"{bare}: no config.yaml (not a d2sr run directory)")):
        d2sr.load_policy(bare / "checkpoint.pt")
    with pytest.raises(d2sr.PolicyError, match="an exported policy .* d2sr evaluate"):
        d2sr.load_policy(tmp_path / "policy.onnx")


def test_env_choices_are_the_table_in_order_without_none(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli(["--policy", "zero", "--env", "FetchStack-v4"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "FetchStack-v4" in err
    assert re.findall(r"'((?:Fetch|Panda)[\w-]+|None)'", err.split("Expected one of")[1]) == list(ENVS)
    with pytest.raises(SystemExit):
        cli(["--help"])
    choices = re.search(r"--env \{([^}]*)\}", capsys.readouterr().out)
    assert choices is not None and re.sub(r"[\s│]+", "", choices.group(1)) == ",".join(ENVS)  # wrapped in the box
