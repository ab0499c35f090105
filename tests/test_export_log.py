"""`d2sr export-log --foxglove`: an episode log as one JSON message per step, read back with the
mcap library's own reader and compared number for number with the episodes and the reward table."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from support.data import make_episode, random_arrays
from support.processes import run_d2sr as d2sr

from d2sr.core.envs import ENVS
from d2sr.core.episode_log import CONFIG_METADATA, EpisodeLog
from d2sr.core.methods import DENSE, SPARSE
from d2sr.core.rewards import reward

REPO = Path(__file__).resolve().parent.parent


def test_the_foxglove_view_holds_every_step_with_the_runs_reward(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    spec = ENVS["FetchPush-v4"]
    episodes = []
    log = EpisodeLog(tmp_path / "episodes.mcap")
    log.add_metadata(CONFIG_METADATA, {"replay": yaml.safe_dump({"dense_reward": "r2"})})
    for index, phase in enumerate((DENSE, SPARSE, DENSE)):
        arrays = random_arrays(rng)
        episode = make_episode(arrays, actor_id="a-1", index=index)
        episode.stored_phase = phase
        log.write("d2sr/x/episodes/a-1", episode, log_time_ns=(10 + index) * 1_000_000_000)
        episodes.append((arrays, phase))
    log.close()

    out = d2sr("export-log", str(tmp_path / "episodes.mcap"), "--foxglove", str(tmp_path / "view.mcap"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"wrote {tmp_path / 'view.mcap'}: 150 steps of 3 episodes on /d2sr/step"

    with open(tmp_path / "view.mcap", "rb") as f:
        reader = make_reader(f)
        (channel,) = reader.get_summary().channels.values()
        (schema,) = reader.get_summary().schemas.values()
        messages = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages()]
    assert (channel.topic, channel.message_encoding, schema.encoding) == ("/d2sr/step", "json", "jsonschema")
    assert set(json.loads(schema.data)["properties"]) >= {"reward", "success", "gripper", "object", "goal"}
    assert len(messages) == 150
    for index, (arrays, phase) in enumerate(episodes):
        rows = [row for _, row in messages if row["episode"] == index]
        stamps = [stamp for stamp, row in messages if row["episode"] == index]
        assert stamps[-1] == (10 + index) * 1_000_000_000 and np.all(np.diff(stamps) == 40_000_000)
        name = "r2" if phase == DENSE else "sparse"  # the log's own dense reward, r2
        expected = reward(name)(
            arrays["observation"][1:, 0:3], arrays["achieved_goal"][1:], arrays["desired_goal"],
            threshold=spec.distance_threshold, has_object=True,
        )  # fmt: skip
        np.testing.assert_allclose([r["reward"] for r in rows], expected, rtol=1e-6)
        np.testing.assert_array_equal([r["success"] for r in rows], arrays["is_success"])
        np.testing.assert_allclose([r["action"] for r in rows], arrays["action"], rtol=1e-6)
        np.testing.assert_allclose(
            [[r["object"][a] for a in "xyz"] for r in rows], arrays["achieved_goal"][1:], rtol=1e-6
        )
        np.testing.assert_allclose([[r["goal"][a] for a in "xyz"] for r in rows], arrays["desired_goal"], rtol=1e-6)
        assert {r["phase"] for r in rows} == {"dense" if phase == DENSE else "sparse"}
        assert {(r["reward_name"], r["stored_phase"]) for r in rows} == {
            (name, "dense" if phase == DENSE else "sparse")
        }

    # --reward dense: every episode under the run's dense reward, each still naming its stored phase.
    out = d2sr(
        "export-log", str(tmp_path / "episodes.mcap"), "--foxglove", str(tmp_path / "dense.mcap"), "--reward", "dense"
    )
    assert out.returncode == 0, out.stderr
    with open(tmp_path / "dense.mcap", "rb") as f:
        rows = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    for index, (arrays, phase) in enumerate(episodes):
        mine = [r for r in rows if r["episode"] == index]
        expected = reward("r2")(
            arrays["observation"][1:, 0:3], arrays["achieved_goal"][1:], arrays["desired_goal"],
            threshold=spec.distance_threshold, has_object=True,
        )  # fmt: skip
        np.testing.assert_allclose([r["reward"] for r in mine], expected, rtol=1e-6)
        assert {(r["phase"], r["reward_name"]) for r in mine} == {("dense", "r2")}
        assert {r["stored_phase"] for r in mine} == {"dense" if phase == DENSE else "sparse"}


def test_the_minari_dataset_holds_the_same_episodes_and_rewards(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    minari = pytest.importorskip("minari")
    rng = np.random.default_rng(5)
    log = EpisodeLog(tmp_path / "episodes.mcap")
    arrays = [random_arrays(rng) for _ in range(3)]
    for index, a in enumerate(arrays):
        episode = make_episode(a, index=index)
        episode.stored_phase, episode.seed = SPARSE, 100 + index
        log.write("d2sr/x/episodes/a-0", episode)
    log.close()
    datasets = tmp_path / "datasets"
    out = d2sr(
        "export-log", str(tmp_path / "episodes.mcap"), "--minari", str(datasets), "--dataset-id", "d2sr/test/push-v0"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == (
        f"wrote Minari dataset d2sr/test/push-v0 in {datasets}: 150 steps of 3 episodes;"
        " rewards: sparse for 3 episodes (--reward stored)"
    )

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(datasets))
    dataset = minari.load_dataset("d2sr/test/push-v0")  # Minari's own reader
    assert (dataset.total_episodes, dataset.total_steps) == (3, 150)
    spec = ENVS["FetchPush-v4"]
    for a, read in zip(arrays, dataset.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(read.observations["observation"], a["observation"])
        np.testing.assert_array_equal(read.observations["achieved_goal"], a["achieved_goal"])
        np.testing.assert_array_equal(read.observations["desired_goal"][:-1], a["desired_goal"])
        np.testing.assert_array_equal(read.actions, a["action"])
        expected = reward("sparse")(
            a["observation"][1:, 0:3], a["achieved_goal"][1:], a["desired_goal"], threshold=spec.distance_threshold
        )
        np.testing.assert_allclose(read.rewards, expected)
        assert not read.terminations.any() and read.truncations[-1] and not read.truncations[:-1].any()
        np.testing.assert_array_equal(read.infos["is_success"][1:], a["is_success"])
    out = d2sr(
        "export-log", str(tmp_path / "episodes.mcap"), "--minari", str(datasets), "--dataset-id", "d2sr/test/push-v0"
    )
    assert out.returncode == 2 and "exists" in out.stderr  # never overwritten


MINARI_NOISE = ("`code_permalink` is set to None", "`author_email` is set to None", "`eval_env` is set to None")
ADROIT = "AdroitHandRelocateDense-v1"


def test_a_minari_dataset_names_each_episodes_reward_and_holds_the_one_chosen(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A D2SR log mixes dense (before the switch) and sparse episodes; the log holds the goals, so
    --reward stored keeps each episode's, sparse and dense recompute all of them (dense: the run's
    configured reward, r2 here), and the dataset says which, per episode and as a whole."""
    minari = pytest.importorskip("minari")
    rng = np.random.default_rng(7)
    log = EpisodeLog(tmp_path / "episodes.mcap")
    log.add_metadata(CONFIG_METADATA, {"replay": yaml.safe_dump({"dense_reward": "r2"})})
    phases = (DENSE, DENSE, SPARSE, SPARSE)
    arrays = [random_arrays(rng) for _ in phases]
    for index, (a, phase) in enumerate(zip(arrays, phases, strict=True)):
        episode = make_episode(a, index=index)
        episode.stored_phase, episode.seed = phase, 10 + index
        log.write("d2sr/x/episodes/a-0", episode)
    log.close()
    spec = ENVS["FetchPush-v4"]

    def rewarded(name: str, a: dict[str, np.ndarray]) -> np.ndarray:
        return reward(name)(
            a["observation"][1:, 0:3], a["achieved_goal"][1:], a["desired_goal"], threshold=spec.distance_threshold
        )

    datasets = tmp_path / "datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(datasets))
    stored = ["r2" if phase == DENSE else "sparse" for phase in phases]
    cases = [  # --reward, extra options, each episode's reward, the env spec's reward_type, the summary
        ("stored", (), stored, "sparse", "r2 for 2 episodes, sparse for 2 episodes (--reward stored)"),
        ("sparse", (), ["sparse"] * 4, "sparse", "sparse for 4 episodes (--reward sparse)"),
        ("dense", (), ["r2"] * 4, "sparse", "r2 for 4 episodes (--reward dense)"),
        ("dense", ("--dense-reward", "r1"), ["r1"] * 4, "dense", "r1 for 4 episodes (--reward dense)"),
    ]
    for n, (choice, extra, names, reward_type, summary) in enumerate(cases):
        dataset_id = f"d2sr/test/push-{choice}{n}-v0"
        out = d2sr("export-log", str(tmp_path / "episodes.mcap"), "--minari", str(datasets),
                   "--dataset-id", dataset_id, "--reward", choice, *extra)  # fmt: skip
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip().endswith(f"200 steps of 4 episodes; rewards: {summary}"), out.stdout
        for noise in (*MINARI_NOISE, ADROIT):
            assert noise not in out.stderr, out.stderr

        dataset = minari.load_dataset(dataset_id)  # Minari's own reader
        attributes = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
        assert [a["reward_name"] for a in attributes] == names
        assert [a["reward_phase"] for a in attributes] == ["sparse" if m == "sparse" else "dense" for m in names]
        assert [a["stored_phase"] for a in attributes] == ["dense", "dense", "sparse", "sparse"]
        assert [a["seed"] for a in attributes] == [10, 11, 12, 13]
        for a, name, read in zip(arrays, names, dataset.iterate_episodes(), strict=True):
            np.testing.assert_allclose(read.rewards, rewarded(name, a), rtol=1e-6)
        metadata = dataset.storage.metadata
        assert metadata["rewards"] == choice
        assert metadata["reward_formulas"] == {name: reward(name).formula for name in set(names)}
        assert dataset.spec.env_spec.kwargs["reward_type"] == reward_type
        assert (f"reward_type ({reward_type}) is the env's own" in metadata["description"]) == (
            names[0] not in ("sparse", "r1")
        )
    # Sparse is the env's own reward: the env the dataset rebuilds rewards as the dataset does.
    env = minari.load_dataset("d2sr/test/push-sparse1-v0").recover_environment()
    assert env.unwrapped.reward_type == "sparse"
    env.close()


def test_minari_loses_only_the_advice_a_local_export_cannot_follow() -> None:
    from d2sr.episode_logs.minari_dataset import quiet_minari

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with quiet_minari():
            for message, module in [
                ("`code_permalink` is set to None. For reproducibility purposes ...", "minari.utils"),
                ("`author_email` is set to None. For longevity purposes ...", "minari.utils"),
                (
                    "`author` is set to None. For longevity purposes ...",
                    "minari.utils",
                ),  # d2sr gives one: a real warning
                ("`code_permalink` is set to None (not Minari's)", "d2sr.cli.export_log"),
            ]:
                warnings.warn_explicit(message, UserWarning, "utils.py", 1, module=module)
            warnings.warn_explicit("`code_permalink` is set to None", FutureWarning, "utils.py", 1, module="minari")
    assert [(str(w.message).split(" (")[0].split(".")[0], w.category) for w in caught] == [
        ("`author` is set to None", UserWarning),
        ("`code_permalink` is set to None", UserWarning),
        ("`code_permalink` is set to None", FutureWarning),
    ]


def test_the_layout_plots_fields_the_view_has() -> None:
    from d2sr.episode_logs.foxglove import STEP_SCHEMA, TOPIC

    layout = json.loads((REPO / "deploy" / "foxglove" / "d2sr-steps.json").read_text())
    paths = [p["value"] for panel in layout["configById"].values() for p in panel.get("paths", [])]
    assert paths
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic == TOPIC
        node = STEP_SCHEMA
        for part in field.split("."):
            node = node["properties"][part]
        assert node["type"] == "number", path


def test_export_log_refuses_bad_inputs(tmp_path: Path) -> None:
    out = d2sr("export-log", str(tmp_path / "none.mcap"), "--foxglove", str(tmp_path / "v.mcap"))
    assert out.returncode == 2 and "no such MCAP file" in out.stderr
    out = d2sr("export-log", str(REPO / "pyproject.toml"), "--foxglove", str(tmp_path / "v.mcap"))
    assert out.returncode == 2 and "not an MCAP file" in out.stderr
    assert not (tmp_path / "v.mcap").exists()
    out = d2sr("export-log", str(tmp_path / "none.mcap"))
    assert out.returncode == 2
    log = EpisodeLog(tmp_path / "e.mcap")
    log.close()
    out = d2sr("export-log", str(tmp_path / "e.mcap"))
    assert out.returncode == 2 and "give --foxglove OUT.mcap, --minari DATASETS_DIR, or both" in out.stderr
    out = d2sr("export-log", str(tmp_path / "e.mcap"), "--minari", str(tmp_path), "--dataset-id", "bad id")
    assert out.returncode == 2 and "expected NAMESPACE/NAME-vN" in out.stderr


def test_a_log_rewarded_by_a_plugin_is_recomputed_with_it_and_said_plainly_when_it_is_not_here(
    tmp_path: Path,
) -> None:
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "log_rewards.py").write_text(
        "def height(*, observation, achieved_goal, desired_goal):\n    return 1.0 * observation[:, 5]\n"
    )
    log = EpisodeLog(tmp_path / "episodes.mcap")
    log.add_metadata(CONFIG_METADATA, {"replay": yaml.safe_dump({"dense_reward": "log_rewards:height"})})
    arrays = random_arrays(np.random.default_rng(6))
    episode = make_episode(arrays, actor_id="a-1", index=0)
    episode.stored_phase = DENSE
    log.write("d2sr/x/episodes/a-1", episode, log_time_ns=10_000_000_000)
    log.close()
    view = tmp_path / "view.mcap"
    here = d2sr("export-log", str(tmp_path / "episodes.mcap"), "--foxglove", str(view), env=with_path(plugins))
    assert here.returncode == 0, here.stderr
    with open(view, "rb") as f:
        rows = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    np.testing.assert_allclose([r["reward"] for r in rows], arrays["observation"][1:, 5], rtol=1e-6)
    assert {r["reward_name"] for r in rows} == {"log_rewards:height"}
    view.unlink()
    elsewhere = d2sr("export-log", str(tmp_path / "episodes.mcap"), "--foxglove", str(view))
    assert elsewhere.returncode == 1 and not view.exists()
    assert "the log's run's dense reward 'log_rewards:height' cannot be computed here" in elsewhere.stderr
    assert "module 'log_rewards' does not import" in elsewhere.stderr


def with_path(folder: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(folder)}
