from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from d2sr.core.envs import ENVS, UnknownEnvError, env_spec, make_env


@pytest.mark.parametrize("env_id", list(ENVS))
def test_specs_match_the_real_envs(env_id: str) -> None:
    spec = env_spec(env_id)
    env = make_env(env_id)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (spec.obs_dim,)
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (spec.goal_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    assert env.spec.max_episode_steps == spec.episode_steps
    assert env.unwrapped.distance_threshold == spec.distance_threshold
    # spec.gripper are the gripper's columns; FetchReach's achieved goal is the gripper itself.
    grip = env.unwrapped._utils.get_site_xpos(env.unwrapped.model, env.unwrapped.data, "robot0:grip")
    np.testing.assert_allclose(obs["observation"][slice(*spec.gripper)], grip, atol=1e-6)
    assert spec.has_object == (not np.allclose(obs["achieved_goal"], grip))
    env.close()


def test_unknown_env_names_the_supported_ones() -> None:
    with pytest.raises(UnknownEnvError, match="unknown env 'FetchSlide-v4'; supported: FetchReach-v4"):
        env_spec("FetchSlide-v4")
    with pytest.raises(UnknownEnvError):
        make_env("CartPole-v1")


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
