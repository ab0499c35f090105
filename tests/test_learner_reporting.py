"""Unit tests of the learner's reporting (services/learner/reporting.py): an old metrics.csv
upgraded to today's header, the epoch row as the one schema of metrics.csv, LearnerMetrics and
TensorBoard, and the rows a resumed learner drops."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import zenoh

if TYPE_CHECKING:
    from d2sr.learner.reporting import EpochRow


def test_a_resumed_runs_old_metrics_csv_gets_todays_header_and_keeps_its_rows(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from d2sr.learner.reporting import CSV_FIELDS, upgrade_header

    path = tmp_path / "metrics.csv"
    old = ["epoch", "env_steps", "test_success", "retired_column"]  # an older schema, and a dropped column
    path.write_text(",".join(old) + "\n1,2500,0.1,x\n2,5000,0.2,y\n")
    upgrade_header(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames or ()) == CSV_FIELDS
    assert [(r["epoch"], r["env_steps"], r["test_success"]) for r in rows] == [
        ("1", "2500", "0.1"),
        ("2", "5000", "0.2"),
    ]
    assert all(r["moved_episodes"] == "" for r in rows)  # what the old schema lacked stays empty
    assert "retired_column" in caplog.text and list(tmp_path.iterdir()) == [path]  # no temporary left
    before = path.read_text()
    upgrade_header(path)  # today's header: left as it is
    assert path.read_text() == before


def _row(**changes: object) -> EpochRow:
    from d2sr.learner.reporting import EpochRow

    values: dict[str, object] = dict(
        epoch=3, env_steps=7500, episodes=150, updates=6000, test_success=0.5, test_final_distance=0.04,
        critic_loss=0.2, actor_loss=-1.5, mean_q=1.4, phase="sparse", switched=1, resets=1, trigger="switch: x",
        wait_share=0.1, updates_per_s=50.0, updates_per_episode=40.0, wall_time_s=120.0, test_s=3.0,
        weights_version=60, moved_episodes=None, reached_episodes=12, epoch_moved=None, epoch_reached=4,
        warmup_updates=0, service_restarts=2,
    )  # fmt: skip
    values.update(changes)
    return EpochRow(**values)  # type: ignore[arg-type]


def test_the_epoch_row_and_the_bus_message_are_one_schema() -> None:
    """Every column but the test's cost is a LearnerMetrics field of the same name, and every
    LearnerMetrics field but the run's names is a column: a metric added to one is in the other."""
    from d2sr.learner.reporting import CSV_FIELDS
    from d2sr.v1.learner_pb2 import LearnerMetrics

    proto = set(LearnerMetrics.DESCRIPTOR.fields_by_name)
    assert set(CSV_FIELDS) - proto == {"test_s"}
    assert proto - set(CSV_FIELDS) == {"method", "run"}


def test_a_row_goes_to_the_csv_the_bus_and_tensorboard_alike() -> None:
    from d2sr.core.methods import SPARSE

    row = _row()
    csv_row = row.csv_row()
    assert csv_row["moved_episodes"] == "" and csv_row["epoch_moved"] == "", "no object: empty cells"
    assert csv_row["service_restarts"] == 2 and csv_row["trigger"] == "switch: x"
    message = row.to_proto(SPARSE, method="d2sr", run="r")
    assert (message.epoch, message.updates, message.run, message.method) == (3, 6000, "r", "d2sr")
    assert message.phase == SPARSE and message.switched is True and message.service_restarts == 2
    assert not message.HasField("moved_episodes"), "absent, not 0, without an object"
    assert message.test_success == pytest.approx(0.5) and message.epoch_reached == 4
    with_object = _row(moved_episodes=5, epoch_moved=1).to_proto(SPARSE, method="d2sr", run="r")
    assert with_object.moved_episodes == 5 and with_object.epoch_moved == 1
    scalars = row.scalars()
    assert scalars["learner/test_success"] == 0.5 and scalars["replay/reached_episodes"] == 12
    assert "replay/moved_episodes" not in scalars and "learner/epoch" not in scalars


def test_a_resumed_learner_drops_the_rows_after_its_checkpoint(tmp_path: Path) -> None:
    from d2sr.learner.reporting import CSV_FIELDS, drop_rows_after

    path = tmp_path / "metrics.csv"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(_row(epoch=e).csv_row() for e in (1, 2, 3))
    drop_rows_after(path, 2)  # the learner died between epoch 3's row and its checkpoint
    with open(path, newline="") as f:
        assert [r["epoch"] for r in csv.DictReader(f)] == ["1", "2"]
    before = path.read_text()
    drop_rows_after(path, 5)
    assert path.read_text() == before, "nothing after the checkpoint: left as it is"


def test_the_trigger_of_an_epochs_row_is_read_back(tmp_path: Path, hub: zenoh.Session) -> None:
    """What a resumed learner checks before it writes a checkpoint's pending trigger again."""
    from d2sr.core.config import LearnerConfig
    from d2sr.learner.reporting import CSV_FIELDS, Reporter

    path = tmp_path / "metrics.csv"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows([_row(epoch=1, trigger="").csv_row(), _row(epoch=2, trigger="reset 2: plateau").csv_row()])
    reporter = Reporter(LearnerConfig(out_dir=tmp_path), hub, "d2sr/r/metrics", fresh=False, resumed_epoch=2)
    assert reporter.trigger_of(2) == "reset 2: plateau" and reporter.trigger_of(1) == ""
    assert reporter.trigger_of(3) is None
    reporter.close()
