"""The console scripts and the operator commands' failure modes."""

from __future__ import annotations

import subprocess
import sys
from functools import partial
from pathlib import Path

import pytest
from support.processes import run_d2sr

from d2sr.cli.main import COMMANDS

d2sr = partial(run_d2sr, timeout=60)


@pytest.mark.parametrize("script", ["d2sr", "d2sr-actor", "d2sr-learner", "d2sr-replay"])
def test_every_console_script_answers_help(script: str) -> None:
    result = d2sr("--help", script=script)
    assert result.returncode == 0, result.stderr
    assert "usage" in result.stdout.lower()


# Call a console script's function with its arguments in a fresh interpreter, then name the heavy
# modules it imported, on the last line of stdout.
CALL_AND_NAME_IMPORTS = """
import importlib, sys
module, function = sys.argv[1].split(":")
try:
    getattr(importlib.import_module(module), function)(sys.argv[2:])
finally:
    heavy = sorted(m for m in ("torch", "mujoco", "matplotlib", "gymnasium_robotics") if m in sys.modules)
    print("imported:", *heavy)
"""
HELP_CALLS = [("d2sr.cli.main:cli", command) for command in COMMANDS] + [
    (f"d2sr.{service}.main:cli",) for service in ("actor", "learner", "replay")
]


@pytest.mark.parametrize("call", HELP_CALLS, ids=lambda call: " ".join(call))
def test_every_command_answers_help_before_loading_torch_or_mujoco(call: tuple[str, ...]) -> None:
    # A --help or a bad argument answers in a blink: torch alone takes seconds of CPU to import.
    result = subprocess.run(
        [sys.executable, "-c", CALL_AND_NAME_IMPORTS, *call, "--help"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    usage, imported = result.stdout.rstrip().rsplit("\n", 1)
    assert "Examples" in usage if call[0] == "d2sr.cli.main:cli" else "usage" in usage.lower()
    assert imported == "imported:", f"{' '.join(call)} --help {imported}"


def test_unknown_command_and_bad_arguments_fail_before_anything_starts(tmp_path: Path) -> None:
    result = d2sr("trian")
    assert result.returncode == 2 and "unknown command 'trian'" in result.stderr
    result = d2sr("train", "--env", "FetchStack-v4", "--runs-dir", str(tmp_path / "runs"))
    assert result.returncode == 2 and "FetchStack-v4" in result.stderr
    assert not (tmp_path / "runs").exists()
    result = d2sr("train", "--resume", str(tmp_path / "nothing"))
    assert result.returncode == 2 and "not a d2sr run directory" in result.stderr
    result = d2sr("plot", str(tmp_path / "missing"))
    assert result.returncode == 2 and "no config.yaml" in result.stderr
    result = d2sr("inspect", str(tmp_path / "missing.mcap"))
    assert result.returncode == 2 and "no such MCAP file" in result.stderr


def test_switch_with_no_learner_gives_up_with_a_clear_message(connect_args: list[str], run_name: str) -> None:
    # It returns (run's 60 s limit) rather than waiting for a learner that never comes.
    result = d2sr("switch", "--run", run_name, "--timeout", "1.5", *connect_args)
    assert result.returncode == 1
    assert f"no learner of run '{run_name}' answered within 1.5 s" in result.stderr


def test_status_with_nothing_running_says_so(connect_args: list[str], run_name: str) -> None:
    result = d2sr("status", "--run", run_name, "--timeout", "1", *connect_args)
    assert result.returncode == 1 and "no service alive" in result.stdout


def test_version_is_the_one_version() -> None:
    from importlib import metadata

    import d2sr

    out = run_d2sr("--version", timeout=60)  # `d2sr` is the package here
    assert out.returncode == 0 and out.stdout.strip() == f"d2sr {d2sr.__version__}"
    assert metadata.version("d2sr") == d2sr.__version__  # the installed distribution's, from the same line


FIXTURES = Path(__file__).parent / "fixtures" / "comparison"


@pytest.mark.parametrize(
    ("command", "usage"),
    [
        ("report", "usage: d2sr report [-h] [OPTIONS] EXPERIMENT_DIR"),
        ("plot", "usage: d2sr plot [-h] [OPTIONS] RUN_DIR..."),
        ("inspect", "usage: d2sr inspect [-h] MCAP..."),
        ("replay-log", "usage: d2sr replay-log [-h] [OPTIONS] MCAP..."),
        ("evaluate", "usage: d2sr evaluate [-h] [OPTIONS] [RUN_DIR]"),
        ("experiment", "usage: d2sr experiment [-h] [OPTIONS] [{baselines,ablation,"),
    ],
)
def test_positional_arguments_show_in_usage(command: str, usage: str) -> None:
    result = d2sr(command, "--help")
    assert result.returncode == 0 and result.stdout.startswith(usage), result.stdout[:200]


@pytest.mark.parametrize(
    "args",
    [
        ["report", str(FIXTURES), "--connect", "tcp/1.2.3.4:1"],
        ["report", str(FIXTURES), "--profile", "cpu"],
        ["plot", str(FIXTURES / "d2sr-s0"), "--run", "zzz"],
        ["inspect", "x.mcap", "--no-multicast"],
        ["evaluate", str(FIXTURES / "d2sr-s0"), "--connect", "tcp/1.2.3.4:1"],
        ["router", "--listen", "tcp/127.0.0.1:0", "--run", "zzz"],
        ["router", "--listen", "tcp/127.0.0.1:0", "--profile", "cpu"],
    ],
)
def test_each_command_takes_only_its_own_options(args: list[str], tmp_path: Path) -> None:
    result = d2sr(*args, cwd=tmp_path)
    assert result.returncode == 2 and "Unrecognized options" in result.stderr, result.stderr
    assert not any(tmp_path.iterdir())  # nothing written, nothing started


def test_inspect_refuses_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    metrics = tmp_path / "metrics.csv"
    metrics.write_text("epoch,env_steps\n1,100\n")
    result = d2sr("inspect", str(metrics))
    assert result.returncode == 2 and f"{metrics}: not an MCAP file" in result.stderr, result.stderr


def test_inspect_counts_the_sample_quality_indicators(tmp_path: Path) -> None:
    """The replay's indicators of a log's episodes, as `d2sr inspect` counts them: how push-120's
    prefixes were measured for the samples trigger's default (docs/design.md)."""
    from support.data import pushed_episode

    from d2sr.core.episode_log import EpisodeLog

    log = EpisodeLog(tmp_path / "episodes.mcap")
    for i, (start, end) in enumerate([((1.3, 0.7, 0.42), (1.3, 0.7, 0.42)), ((1.3, 0.7, 0.42), (1.4, 0.79, 0.42))]):
        episode = pushed_episode(start, end, goal=(1.4, 0.8, 0.42))
        episode.episode_index = i
        log.write("d2sr/x/episodes/a-0", episode)
    log.close()
    result = d2sr("inspect", str(log.path))
    assert result.returncode == 0, result.stderr
    assert "sample quality: 1 reached the goal, 1 of 2 moved the object (0.500)" in result.stdout


def test_report_out_leaves_the_experiment_folder_as_it_was(tmp_path: Path) -> None:
    import shutil

    experiment = tmp_path / "exp"
    shutil.copytree(FIXTURES, experiment)
    before = {p: p.stat().st_mtime_ns for p in experiment.rglob("*")}
    result = d2sr("report", str(experiment), "--out", str(tmp_path / "out"), timeout=180)
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["exp.png", "report.md"]
    assert "exp.png" in (tmp_path / "out" / "report.md").read_text()
    assert {p: p.stat().st_mtime_ns for p in experiment.rglob("*")} == before


def test_plot_by_method_counts_seeds_not_runs(tmp_path: Path) -> None:
    import shutil

    for name in ("d2sr-s0", "d2sr-s1", "sparse-s0"):
        shutil.copytree(FIXTURES / name, tmp_path / name)
    shutil.copytree(FIXTURES / "d2sr-s0", tmp_path / "d2sr-r1-s0")  # another variant of D2SR, seed 0 again
    dirs = [str(tmp_path / n) for n in ("d2sr-s0", "d2sr-s1", "d2sr-r1-s0", "sparse-s0")]
    result = d2sr("plot", *dirs, "--label-by", "method", "--out", str(tmp_path / "m.png"))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"wrote {tmp_path / 'm.png'}: D2SR (2 seeds), Sparse (1 seed)"


def test_the_readme_names_every_d2sr_command() -> None:
    from d2sr.cli.main import COMMANDS

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    (row,) = [line for line in readme.splitlines() if line.startswith("| `src/d2sr/cli/` |")]
    assert [c for c in COMMANDS if f"`{c}`" not in row] == []
