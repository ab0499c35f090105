"""The console scripts and the operator commands' failure modes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def run(*args: str, timeout: float = 60, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=cwd)


@pytest.mark.parametrize("script", ["d2sr", "d2sr-actor", "d2sr-learner", "d2sr-replay"])
def test_every_console_script_answers_help(script: str) -> None:
    result = run(str(BIN / script), "--help")
    assert result.returncode == 0, result.stderr
    assert "usage" in result.stdout.lower()


@pytest.mark.parametrize(
    "command", ["train", "switch", "status", "inspect", "replay-log", "experiment", "plot", "router"]
)
def test_every_d2sr_command_answers_help_with_examples(command: str) -> None:
    result = run(str(BIN / "d2sr"), command, "--help")
    assert result.returncode == 0, result.stderr
    assert "Examples" in result.stdout


def test_unknown_command_and_bad_arguments_fail_before_anything_starts(tmp_path: Path) -> None:
    result = run(str(BIN / "d2sr"), "trian")
    assert result.returncode == 2 and "unknown command 'trian'" in result.stderr
    result = run(str(BIN / "d2sr"), "train", "--env", "FetchSlide-v4", "--runs-dir", str(tmp_path / "runs"))
    assert result.returncode == 2 and "FetchSlide-v4" in result.stderr
    assert not (tmp_path / "runs").exists()
    result = run(str(BIN / "d2sr"), "train", "--resume", str(tmp_path / "nothing"))
    assert result.returncode == 2 and "not a d2sr run directory" in result.stderr
    result = run(str(BIN / "d2sr"), "plot", str(tmp_path / "missing"))
    assert result.returncode == 2 and "no config.yaml" in result.stderr
    result = run(str(BIN / "d2sr"), "inspect", str(tmp_path / "missing.mcap"))
    assert result.returncode == 2 and "no such MCAP file" in result.stderr


def test_switch_with_no_learner_gives_up_with_a_clear_message(connect_args: list[str], run_name: str) -> None:
    # It returns (run's 60 s limit) rather than waiting for a learner that never comes.
    result = run(str(BIN / "d2sr"), "switch", "--run", run_name, "--timeout", "1.5", *connect_args)
    assert result.returncode == 1
    assert f"no learner of run '{run_name}' answered within 1.5 s" in result.stderr


def test_status_with_nothing_running_says_so(connect_args: list[str], run_name: str) -> None:
    result = run(str(BIN / "d2sr"), "status", "--run", run_name, "--timeout", "1", *connect_args)
    assert result.returncode == 1 and "no service alive" in result.stdout


def test_version_is_the_one_version() -> None:
    from importlib import metadata

    import d2sr

    out = subprocess.run([str(BIN / "d2sr"), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"d2sr {d2sr.__version__}"
    assert metadata.version("d2sr") == d2sr.__version__  # the installed distribution's, from the same line
