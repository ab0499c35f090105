"""tools/track_runs.py: what a session commits of an experiment so that a new machine resumes it:
a run in progress and a prefix keep their checkpoint and episode logs tracked (ignored files,
force-added), a finished run only its small files, and a missing folder is refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "tools" / "track_runs.py"


def git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True, text=True).stdout


def make_run(root: Path, name: str, *, finished: bool) -> None:
    run = root / name
    run.mkdir(parents=True)
    for file in ("config.yaml", "metrics.csv", "checkpoint.pt", "episodes.mcap", "episodes.1.mcap"):
        (run / file).write_text(file)
    (run / "logs").mkdir()
    (run / "logs" / "learner.log").write_text("not tracked")
    if finished:
        (run / "evaluation.json").write_text("{}")
        (run / "policy.pt").write_text("policy")


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    git(tmp_path, "init", "--quiet")
    (tmp_path / ".gitignore").write_text("*.pt\n*.mcap\n!**/policy.pt\n")
    root = tmp_path / "exp"
    make_run(root, "prefix-s0", finished=False)
    make_run(root, "d2sr-s0", finished=True)
    make_run(root, "sparse-s0", finished=False)
    return tmp_path


def track(repo: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=repo, capture_output=True, text=True)


def test_runs_in_progress_and_prefixes_keep_what_resumes_them_and_finished_runs_their_small_files(repo: Path) -> None:
    assert track(repo, "exp").returncode == 0
    staged = set(git(repo, "ls-files").split())
    resume = {"checkpoint.pt", "episodes.mcap", "episodes.1.mcap"}
    for run in ("prefix-s0", "sparse-s0"):
        assert {f"exp/{run}/{f}" for f in {"config.yaml", "metrics.csv", *resume}} <= staged
    assert {"exp/d2sr-s0/evaluation.json", "exp/d2sr-s0/policy.pt", "exp/d2sr-s0/metrics.csv"} <= staged
    assert not {f"exp/d2sr-s0/{f}" for f in resume} & staged
    assert not any("/logs/" in path for path in staged)


def test_a_run_that_finishes_releases_its_resume_files_and_prefixes_go_on_request(repo: Path) -> None:
    track(repo, "exp")
    git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "--quiet", "-m", "runs")
    (repo / "exp" / "sparse-s0" / "evaluation.json").write_text("{}")
    track(repo, "exp")
    staged = set(git(repo, "ls-files").split())
    assert "exp/sparse-s0/checkpoint.pt" not in staged and "exp/sparse-s0/evaluation.json" in staged
    assert (repo / "exp" / "sparse-s0" / "checkpoint.pt").is_file()  # untracked, not deleted
    assert "exp/prefix-s0/checkpoint.pt" in staged
    track(repo, "exp", "--release-prefixes")
    assert "exp/prefix-s0/episodes.mcap" not in set(git(repo, "ls-files").split())


def test_a_missing_experiment_folder_is_refused_by_name(repo: Path) -> None:
    result = track(repo, "exp", "no-such-exp")
    assert result.returncode == 2 and "no-such-exp: no such experiment folder" in result.stderr
    assert git(repo, "ls-files") == ""  # refused before anything is staged
