"""Unit tests of the learner's reporting (services/learner/reporting.py): an old metrics.csv
upgraded to today's header."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest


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
