from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from support.processes import TINY, run_d2sr

from d2sr.core.envs import ENVS, PANDA, EnvSpec, MissingSuiteError, UnknownEnvError, env_spec, make_env


def gripper_position(env: gym.Env, spec: EnvSpec) -> np.ndarray:
    """Where the suite itself says the gripper is (not read from the observation)."""
    sim = env.unwrapped
    if spec.suite == PANDA:
        return sim.robot.get_ee_position()
    return sim._utils.get_site_xpos(sim.model, sim.data, "robot0:grip")


@pytest.mark.parametrize("env_id", list(ENVS))
def test_specs_match_the_real_envs(env_id: str) -> None:
    spec = env_spec(env_id)
    if spec.suite == PANDA:
        pytest.importorskip("panda_gym", reason="the panda extra is not installed")
    env = make_env(env_id)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (spec.obs_dim,)
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (spec.goal_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    assert env.spec.max_episode_steps == spec.episode_steps
    threshold = env.unwrapped.task.distance_threshold if spec.suite == PANDA else env.unwrapped.distance_threshold
    assert threshold == spec.distance_threshold
    # spec.gripper are the gripper's columns; a Reach task's achieved goal is the gripper itself,
    # and where there is an object its columns hold the achieved goal, a few steps in as well.
    grip = gripper_position(env, spec)
    for _ in range(3):
        np.testing.assert_allclose(obs["observation"][slice(*spec.gripper)], grip, atol=1e-6)
        assert spec.has_object == (not np.allclose(obs["achieved_goal"], grip))
        if spec.object_columns is not None:
            np.testing.assert_allclose(obs["observation"][slice(*spec.object_columns)], obs["achieved_goal"], atol=1e-6)
        obs, *_ = env.step(env.action_space.sample())
        grip = gripper_position(env, spec)
    env.close()


def test_unknown_env_names_the_supported_ones() -> None:
    with pytest.raises(UnknownEnvError, match="unknown env 'FetchStack-v4'; supported: FetchReach-v4"):
        env_spec("FetchStack-v4")
    with pytest.raises(UnknownEnvError):
        make_env("CartPole-v1")


def test_a_suite_that_is_not_installed_is_named_with_what_installs_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "panda_gym", None)  # an import of it fails, as without the extra
    with pytest.raises(MissingSuiteError, match=r"PandaPush-v3 needs d2sr\[panda\] \(panda-gym, PyBullet\)"):
        make_env("PandaPush-v3")


ADROIT = "AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1, AdroitHandDoorDense-v1"
FORKSERVER = """
import multiprocessing as mp, os
from d2sr.actor.supervisor import PRELOAD
ctx = mp.get_context("forkserver")
ctx.set_forkserver_preload(PRELOAD)
worker = ctx.Process(target=os.getpid)
worker.start()
worker.join()
print(worker.exitcode)
"""


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_gymnasium_robotics_is_imported_without_its_adroit_notice_and_with_any_other() -> None:
    """gymnasium-robotics prints a notice about Adroit envs d2sr never runs on every import: in
    every command that makes an env and at the top of every actor log (its forkserver preloads it)."""
    bare = _python("import gymnasium_robotics")
    if ADROIT not in bare.stderr:
        pytest.skip("this gymnasium-robotics prints no Adroit notice")
    made = _python("from d2sr.core.envs import make_env; make_env('FetchReach-v4').close(); print('made')")
    assert made.returncode == 0 and made.stdout.strip() == "made", made.stderr
    assert ADROIT not in made.stderr
    actors = _python(FORKSERVER)
    assert actors.returncode == 0 and actors.stdout.strip() == "0", actors.stderr
    assert ADROIT not in actors.stderr
    # Only that notice: one Farama publishes for this version later still prints.
    other = _python(
        "from importlib.metadata import version\n"
        "from farama_notifications import notifications\n"
        "notifications['gymnasium_robotics'][version('gymnasium-robotics')] = 'a notice that matters'\n"
        "from d2sr.core.envs import register_robotics_envs\n"
        "register_robotics_envs()\n"
    )
    assert other.returncode == 0 and other.stderr.strip() == "a notice that matters", other.stderr


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["FetchSlide-v4", "PandaReach-v3"])
def test_a_new_task_of_the_table_trains_an_epoch(env_id: str, tmp_path: Path) -> None:
    if env_spec(env_id).suite == PANDA:
        pytest.importorskip("panda_gym", reason="the panda extra is not installed")
    settings = tmp_path / "tiny.toml"
    settings.write_text(TINY)
    out = run_d2sr("train", "--env", env_id, "--epochs", "1", "--actors", "1", "--runs-dir", str(tmp_path),
                   "--config", str(settings), "--no-multicast")  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = (tmp_path / "default" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("1,")
