"""`d2sr experiment` runs every (variant, seed), keeps finished runs when run again, and
`d2sr plot` draws the comparison."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from support import free_port

BIN = Path(sys.executable).parent
TINY = """
[learner]
episodes_per_epoch = 2
eval_episodes = 1
batch_size = 32
hidden_sizes = [32]
[train]
updates_per_episode = 6.25  # 4 sampled transitions per inserted one at batch 32
[replay]
min_size_to_sample = 100
"""


def d2sr(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "d2sr"), *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_noise_experiment_runs_resumes_and_plots(tmp_path: Path) -> None:
    settings = tmp_path / "tiny.toml"
    settings.write_text(TINY)
    args = ["noise", "--seeds", "1", "--env", "FetchReach-v4", "--epochs", "2", "--switch-epoch", "1",
            "--actors", "1", "--runs-dir", str(tmp_path), "--config", str(settings), "--no-multicast",
            "--hub", f"tcp/127.0.0.1:{free_port()}"]  # fmt: skip
    first = d2sr("experiment", *args)
    assert first.returncode == 0, first.stdout + first.stderr
    root = tmp_path / "noise"
    for name, noise in (("d2sr-s0", 0.0), ("d2sr-noise-s0", 0.01)):
        config = yaml.safe_load((root / name / "config.yaml").read_text())
        assert config["train"]["noise"] == noise and config["actor"]["obs_noise"] == noise
        assert config["replay"]["reward_noise"] == noise and config["train"]["method"] == "d2sr"
        assert len((root / name / "metrics.csv").read_text().splitlines()) == 3  # header + 2 epochs
    assert (root / "noise.png").read_bytes()[:4] == b"\x89PNG"

    again = d2sr("experiment", *args)
    assert again.returncode == 0, again.stderr
    assert again.stdout.count("finished, kept") == 2

    out = tmp_path / "cmp.png"
    plotted = d2sr("plot", str(root / "d2sr-s0"), str(root / "d2sr-noise-s0"), "--label-by", "noise", "--out", str(out))
    assert plotted.returncode == 0, plotted.stderr
    assert "D2SR (1 seeds)" in plotted.stdout and "D2SR + noise (1 seeds)" in plotted.stdout
    assert out.read_bytes()[:4] == b"\x89PNG"
