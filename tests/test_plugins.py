"""d2sr.core.plugins: a dense reward named MODULE:NAME or by an installed package's entry point is
found, checked and recorded with its package's version; every kind of bad plug-in is refused
with its name and the problem, before anything trains (on a probe batch from the env's own
observation space) and while it runs (a result not as promised is an error, never a reward)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from d2sr.core import envs
from d2sr.core.envs import ENVS, env_spec, make_env
from d2sr.core.plugins import (
    REWARD_GROUP,
    PluginError,
    call_reward,
    find,
    load_env_spec,
    load_reward,
    probe_reward,
)

REWARDS = """
import numpy as np

def shaped(*, observation, achieved_goal, desired_goal):
    return -np.linalg.norm(achieved_goal - desired_goal, axis=-1)
shaped.low, shaped.high = -2.0, 0.0

def unbounded(*, observation, achieved_goal, desired_goal, scale=1.0):
    return scale * observation[:, 0]

def positional(observation, achieved_goal, desired_goal, /):
    return observation[:, 0]

def wants_more(*, observation, achieved_goal, desired_goal, weights):
    return observation[:, 0]

def one_column(*, observation, achieved_goal, desired_goal):
    return observation[:, :1]

def counts(*, observation, achieved_goal, desired_goal):
    return np.zeros(len(observation), dtype=np.int64)

def holes(*, observation, achieved_goal, desired_goal):
    out = np.zeros(len(observation))
    out[0] = np.nan
    return out

def raises(*, observation, achieved_goal, desired_goal):
    raise KeyError("gripper")

def bad_bounds(*, observation, achieved_goal, desired_goal):
    return observation[:, 0]
bad_bounds.low, bad_bounds.high = 1.0, -1.0

def text_bound(*, observation, achieved_goal, desired_goal):
    return observation[:, 0]
text_bound.high = "zero"

NOT_A_FUNCTION = 3
"""


@pytest.fixture
def plugin_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A module of rewards on sys.path, one that fails to import, and an installed package
    (a dist-info with entry points: what pip leaves) providing two of them."""
    (tmp_path / "my_rewards.py").write_text(REWARDS)
    (tmp_path / "broken_rewards.py").write_text("import no_such_dependency_of_a_plugin\n")
    dist = tmp_path / "my_rewards-1.2.3.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-rewards\nVersion: 1.2.3\n")
    (dist / "top_level.txt").write_text("my_rewards\n")
    (dist / "RECORD").write_text("my_rewards.py,,\n")
    (dist / "entry_points.txt").write_text(
        textwrap.dedent(f"""
        [{REWARD_GROUP}]
        shaped = my_rewards:shaped
        broken = my_rewards:no_such_reward
        """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def batch(rows: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return rng.normal(size=(rows, 10)), rng.normal(size=(rows, 3)), rng.normal(size=(rows, 3))


def test_a_reward_named_module_colon_name_is_called_with_its_bounds(plugin_path: Path) -> None:
    plugin = load_reward("my_rewards:shaped")
    obs, achieved, goal = batch()
    np.testing.assert_allclose(
        call_reward(plugin, obs, achieved, goal), -np.linalg.norm(achieved - goal, axis=-1), rtol=1e-6
    )
    assert call_reward(plugin, obs, achieved, goal).dtype == np.float32
    assert (plugin.low, plugin.high, plugin.bounded) == (-2.0, 0.0, True)
    unbounded = load_reward("my_rewards:unbounded")  # an optional argument with a default is fine
    assert not unbounded.bounded and unbounded.low == -np.inf and unbounded.high == np.inf


def test_an_entry_point_is_found_by_name_and_recorded_with_its_packages_version(plugin_path: Path) -> None:
    plugin = load_reward("shaped")
    assert plugin.found.provenance() == {"plugin": "my_rewards:shaped", "package": "my-rewards", "version": "1.2.3"}
    by_module = find("my_rewards:shaped", REWARD_GROUP, "--dense-reward")
    assert by_module.provenance() == {"plugin": "my_rewards:shaped", "package": "my-rewards", "version": "1.2.3"}


@pytest.mark.parametrize(
    ("ref", "problem"),
    [
        ("broken_rewards:shaped", "module 'broken_rewards' does not import: ModuleNotFoundError"),
        ("my_rewards:missing", "module 'my_rewards' has no 'missing'"),
        ("my_rewards:", "expected MODULE:NAME"),
        ("my_rewards:NOT_A_FUNCTION", "my_rewards:NOT_A_FUNCTION is a int, not a function"),
        ("my_rewards:positional", "takes (observation, achieved_goal, desired_goal, /); a dense reward is called as"),
        ("my_rewards:wants_more", "takes (*, observation, achieved_goal, desired_goal, weights)"),
        ("my_rewards:bad_bounds", "its low bound 1.0 is above its high bound -1.0"),
        ("my_rewards:text_bound", "its 'high' attribute 'zero' is not a number"),
        ("no_such_name", "no plug-in of that name in entry-point group 'd2sr.rewards' (installed: broken, "),
        ("broken", "entry point 'my_rewards:no_such_reward' does not load"),
    ],
)
def test_a_bad_plugin_is_refused_by_name_before_it_is_used(plugin_path: Path, ref: str, problem: str) -> None:
    with pytest.raises(PluginError) as refused:
        load_reward(ref)
    assert str(refused.value).startswith(f"--dense-reward {ref!r}: ")
    assert problem in str(refused.value)


@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("one_column", "returned shape (16, 1) for 16 rows; expected (16,)"),
        ("counts", "returned dtype int64; expected a float array"),
        ("holes", "returned 1 non-finite values of 16"),
        ("raises", "raised: KeyError: 'gripper'"),
    ],
)
def test_the_probe_on_the_envs_own_observation_space_refuses_a_result_not_as_promised(
    plugin_path: Path, name: str, problem: str
) -> None:
    env = make_env("FetchReach-v4")
    plugin = load_reward(f"my_rewards:{name}")  # its signature is right: only a call shows it
    with pytest.raises(
        PluginError, match=f"dense reward 'my_rewards:{name}' {problem}".replace("(", r"\(").replace(")", r"\)")
    ):
        probe_reward(plugin, env.observation_space)
    probe_reward(load_reward("my_rewards:shaped"), env.observation_space)  # a good one passes
    env.close()


EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "own-task" / "src"
SPECS = """
import dataclasses
from d2sr.core.envs import ENVS
from d2sr_pointmass import SPEC

wrong_obs = dataclasses.replace(SPEC, obs_dim=7)
wrong_columns = dataclasses.replace(SPEC, gripper=(4, 7))
unregistered = dataclasses.replace(SPEC, env_id="NoSuchEnv-v0")
push_otherwise = dataclasses.replace(ENVS["FetchPush-v4"], episode_steps=100)
not_a_spec = {"env_id": "PointMassReach-v0"}
"""


@pytest.fixture
def example_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The worked example's package on sys.path (not installed), specs of it gone wrong beside
    it, and the env table as it was afterwards."""
    (tmp_path / "my_specs.py").write_text(SPECS)
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr("d2sr.core.envs.ENVS", dict(ENVS))
    monkeypatch.setattr("d2sr.core.plugins.ENVS", envs.ENVS)


def test_an_env_spec_plugin_joins_the_env_table_once_checked_against_its_env(example_path: None) -> None:
    spec, found = load_env_spec("d2sr_pointmass:SPEC")
    assert env_spec("PointMassReach-v0") is spec and found.target == "d2sr_pointmass:SPEC"
    env = make_env("PointMassReach-v0")  # its suite is the example's module
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (spec.obs_dim,) and not spec.has_object
    env.close()


@pytest.mark.parametrize(
    ("ref", "problem"),
    [
        ("my_specs:not_a_spec", "my_specs:not_a_spec is a dict, not a d2sr.core.envs.EnvSpec"),
        ("my_specs:wrong_obs", "the spec does not match PointMassReach-v0: obs_dim 7 (the env: 6)"),
        ("my_specs:wrong_columns", "gripper columns (4, 7) must be 3 columns (goal_dim) of the 6 of the observation"),
        ("my_specs:unregistered", "gymnasium cannot make 'NoSuchEnv-v0'"),
        ("my_specs:push_otherwise", "FetchPush-v4 is in d2sr's env table with other facts"),
        ("no_such_spec", "no plug-in of that name in entry-point group 'd2sr.envs'"),
    ],
)
def test_a_bad_env_spec_is_refused_by_name(example_path: None, ref: str, problem: str) -> None:
    with pytest.raises(PluginError) as refused:
        load_env_spec(ref)
    assert str(refused.value).startswith(f"--env-spec {ref!r}: ") and problem in str(refused.value)
    assert "PointMassReach-v0" not in envs.ENVS
