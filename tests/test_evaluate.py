"""`d2sr evaluate` on a FetchReach-v4 run trained by the real `d2sr train` (real processes,
real MuJoCo): agreement with the learner's own test, the JSON outputs, a rendered GIF, and
every error that must stop it (exit 2, one clear line) before any episode runs."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import yaml
from support import free_port

from d2sr.cli.evaluate import VIDEO_FPS, cli, episode_seeds, wilson_interval, write_video

BIN = Path(sys.executable).parent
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
    "method",
    "epoch",
    "env_steps",
    "seed",
    "obs_noise",
}


def d2sr(*args: str, env: dict[str, str] | None = None, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / "d2sr"), *args], capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})}
    )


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
    assert data["env_id"] == "FetchReach-v4" and data["method"] == "sparse" and data["seed"] == 0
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
    result = d2sr("evaluate", str(run_dir), "--video", str(tmp_path / "x.gif"), env={"MUJOCO_GL": "bogus"})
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
    _fails([str(tmp_path)], "no checkpoint.pt (not a d2sr run directory)", capsys)
    _fails([str(run_dir), "--episodes", "0"], "--episodes must be > 0", capsys)
    _fails([str(run_dir), "--video", str(tmp_path / "x.avi")], "must end in .gif or .mp4", capsys)
    _fails(
        [str(run_dir), "--env", "FetchPush-v4"], "the checkpoint is of FetchReach-v4, not --env FetchPush-v4", capsys
    )
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    shutil.copy(run_dir / "config.yaml", corrupt / "config.yaml")
    (corrupt / "checkpoint.pt").write_bytes((run_dir / "checkpoint.pt").read_bytes()[:4096])
    _fails([str(corrupt)], "corrupt checkpoint", capsys)
    (corrupt / "checkpoint.pt").write_bytes(b"not a checkpoint")
    _fails([str(corrupt)], "corrupt checkpoint", capsys)
    assert not (corrupt / "evaluation.json").exists() and not (tmp_path / "x.avi").exists()
