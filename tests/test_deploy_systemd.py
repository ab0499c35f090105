"""deploy/systemd/: the unit templates are valid for systemd, and their ExecStart lines, expanded
the way systemd expands them (instance name, EnvironmentFile variables), start a router, a replay,
a learner and an actor that train together through the router; a restarted learner unit resumes
from its checkpoint."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest
from support.processes import REPO, ServiceProcess, free_port

UNITS = REPO / "deploy" / "systemd"
SERVICES = ("router", "replay", "learner", "actor")
OPT = "/opt/d2sr"  # where the units expect the checkout
ETC = "/etc/d2sr"


def unit_text(service: str, opt: Path, etc: Path) -> str:
    return (UNITS / f"d2sr-{service}@.service").read_text().replace(OPT, str(opt)).replace(ETC, str(etc))


def directive(text: str, name: str) -> list[str]:
    """Values of `name=` in a unit file, with continuation lines joined."""
    joined = re.sub(r"\\\n", " ", text)
    return [line.split("=", 1)[1].strip() for line in joined.splitlines() if line.startswith(f"{name}=")]


def read_env_file(path: Path) -> dict[str, str]:
    values: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, value = line.split("=", 1)
            values[key.strip()] = value.strip().strip('"')
    return values


def exec_argv(command: str, instance: str, env: Mapping[str, str]) -> list[str]:
    """systemd's ExecStart expansion: %i, then words; `${X}` is one word, a bare `$X` word splits on
    whitespace, `$$` is a literal `$`."""
    words: list[str] = []
    for word in shlex.split(command.replace("%i", instance)):
        if re.fullmatch(r"\$[A-Za-z_][A-Za-z0-9_]*", word):
            words.extend(env.get(word[1:], "").split())
            continue
        word = word.replace("$$", "\0")
        word = re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}", lambda m: env.get(m.group(1), ""), word)
        words.append(word.replace("\0", "$"))
    return words


class UnitProcess(ServiceProcess):
    """What systemd would run for one unit: its expanded ExecStart, in its WorkingDirectory."""

    def __init__(self, argv: Sequence[str], cwd: Path, env: Mapping[str, str], log_path: Path) -> None:
        self.module = argv[0]
        self.args = list(argv[1:])
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - lives as long as the process
        self.proc = subprocess.Popen(
            list(argv),
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", **env},
            cwd=cwd,
            start_new_session=True,
        )


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    etc = tmp_path / "etc"
    etc.mkdir()
    shutil.copy(UNITS / "example.env", etc / "exp1.env")
    for service in SERVICES:
        (tmp_path / f"d2sr-{service}@.service").write_text(unit_text(service, REPO, etc))
    instances = [str(tmp_path / f"d2sr-{service}@exp1.service") for service in SERVICES]
    result = subprocess.run(["systemd-analyze", "verify", *instances], capture_output=True, text=True, timeout=60)
    # verify exits 0 on ignored (misspelt) settings; it only says so: any output is a defect.
    assert result.returncode == 0 and not (result.stdout + result.stderr).strip(), result.stdout + result.stderr


def test_unit_templates_have_the_promised_settings() -> None:
    for service in SERVICES:
        text = (UNITS / f"d2sr-{service}@.service").read_text()
        assert directive(text, "Restart") == ["on-failure"]
        assert directive(text, "KillSignal") == ["SIGTERM"]
        assert directive(text, "EnvironmentFile")[0] == f"{ETC}/%i.env"
        if service != "router":  # one router serves every run; the others take the run from the instance
            assert "--run %i" in directive(text, "ExecStart")[0]
    env = read_env_file(UNITS / "example.env")
    for role in ("REPLAY", "LEARNER", "ACTOR"):
        assert (REPO / env[f"D2SR_{role}_ZENOH_CONFIG"]).is_file()
    assert (REPO / env["D2SR_ROUTER_CONFIG"]).is_file()


@pytest.mark.slow
def test_unit_commands_train_through_the_router_and_the_learner_resumes(tmp_path: Path, run_name: str) -> None:
    # The checkout as the units see it: /opt/d2sr with deploy/ and .venv/, runs/ written there.
    opt, etc = tmp_path / "opt", tmp_path / "etc"
    opt.mkdir()
    etc.mkdir()
    (opt / "deploy").symlink_to(REPO / "deploy")
    (opt / ".venv").symlink_to(REPO / ".venv")
    port = free_port()
    router_config = tmp_path / "router.json5"
    router_config.write_text(
        (REPO / "deploy" / "router.json5").read_text().replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}")
    )
    shutil.copy(UNITS / "example.env", etc / f"{run_name}.env")
    (etc / f"{run_name}.local.env").write_text(
        "\n".join(
            [
                f"D2SR_ROUTER=tcp/127.0.0.1:{port}",
                f"D2SR_ROUTER_CONFIG={router_config}",
                "D2SR_ENV=FetchReach-v4",
                "D2SR_ACTORS=1",
                "D2SR_REPLAY_ARGS=--profile cpu --min-size-to-sample 200 --updates-per-episode 40",
                "D2SR_LEARNER_ARGS=--profile cpu --hidden-sizes 32 32 --batch-size 64 --episodes-per-epoch 4 "
                "--eval-episodes 2 --epochs 1000 --switch-epoch 0",
                "D2SR_ACTOR_ARGS=--seed 3 --id-prefix unit",
            ]
        )
    )
    started: list[UnitProcess] = []

    def start(service: str) -> UnitProcess:
        text = unit_text(service, opt, etc)
        env: dict[str, str] = {}
        for entry in directive(text, "EnvironmentFile"):
            optional = entry.startswith("-")
            path = Path(entry.lstrip("-").replace("%i", run_name))
            if path.is_file() or not optional:
                env.update(read_env_file(path))
        (workdir,) = directive(text, "WorkingDirectory")
        (command,) = directive(text, "ExecStart")
        proc = UnitProcess(
            exec_argv(command, run_name, env), Path(workdir), env, tmp_path / f"{service}-{len(started)}.log"
        )
        started.append(proc)
        return proc

    try:
        router = start("router")
        router.wait_for_log("router ready", 30)
        replay, learner, actor = start("replay"), start("learner"), start("actor")
        replay.wait_for_log("replay ready", 60)
        learner.wait_for_log("learner ready", 90)
        actor.wait_for_log("actor ready", 60)
        learner.wait_for_log("epoch 2/1000", 90)
        assert "(resumed)" not in learner.log()  # no checkpoint yet: a first start is a fresh one
        assert learner.terminate() == 0, learner.log()
        assert (opt / "runs" / run_name / "checkpoint.pt").is_file()

        again = start("learner")  # what Restart=on-failure (or a reboot) does
        again.wait_for_log("learner ready", 90)
        ready = next(line for line in again.log().splitlines() if "learner ready" in line)
        assert "(resumed)" in ready, ready
        resumed_at = int(re.search(r"epoch=(\d+)/", ready).group(1))  # type: ignore[union-attr]
        assert resumed_at >= 2, ready
        again.wait_for_log(f"epoch {resumed_at + 1}/1000", 90)
        for proc in (again, actor, replay, router):
            assert proc.terminate() == 0, proc.log()
    finally:
        for proc in started:
            if proc.alive():
                proc.proc.kill()
                proc.proc.wait()
