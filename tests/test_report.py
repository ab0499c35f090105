"""`d2sr report` and the joined curves of branched runs, on a small hand-made experiment
(tests/fixtures/report/exp: a prefix, two branches of it, an unbranched label with two seeds).

Expected numbers are computed here from the fixture's CSVs and JSON with the stdlib, never
copied from the report's output."""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import statistics
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import yaml
from support.processes import run_d2sr

from d2sr.analysis.labels import display_name, group_order
from d2sr.analysis.plots import plot_curve, plot_run, plot_runs
from d2sr.analysis.report import report
from d2sr.core.run_dir import read_run_curve

FIXTURE = Path(__file__).parent / "fixtures" / "report" / "exp"
PAPER = {"d2sr": "D2SR", "d2s": "D2S", "sparse": "Sparse"}


d2sr = partial(run_d2sr, timeout=120)


@pytest.fixture
def exp(tmp_path: Path) -> Path:
    """A writable copy of the fixture experiment."""
    return Path(shutil.copytree(FIXTURE, tmp_path / "exp"))


def rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def joined(run_dir: Path) -> list[dict[str, str]]:
    """The test's own join: the sibling prefix's rows before the branch's first epoch, then the branch's."""
    train = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]
    own = rows(run_dir)
    if not train.get("branch_from"):
        return own
    prefix = rows(run_dir.parent / Path(train["branch_from"]).name)
    return [r for r in prefix if int(r["epoch"]) < int(own[0]["epoch"])] + own


def table(markdown: str, first_header: str, having: str = "") -> list[dict[str, str]]:
    """The markdown table whose header starts with `first_header` (and names `having`), as dicts by column."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header} |") and f"| {having}" in line)
    header = [c.strip() for c in lines[start].strip("|").split("|")]
    out = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        out.append(dict(zip(header, (c.strip() for c in line.strip("|").split("|")), strict=True)))
    return out


def mean_std(cell: str) -> tuple[float, float]:
    """'0.150 ± 0.050' (or '0.300' for one seed) as numbers."""
    m = re.match(r"([0-9.]+)(?: ± ([0-9.]+))?", cell)
    assert m, cell
    return float(m[1]), float(m[2] or 0.0)


def seconds(cell: str) -> int:
    h, m, s = (int(x) for x in cell.split(":"))
    return h * 3600 + m * 60 + s


RUNS = ("prefix-s0", "d2sr-s0", "d2s-s0", "sparse-s0", "sparse-s1")


def test_report_tables_match_the_csvs_and_the_figure_is_written(exp: Path) -> None:
    result = d2sr("report", str(exp))
    assert result.returncode == 0, result.stderr
    assert result.stdout == (exp / "report.md").read_text()
    assert (exp / "exp.png").read_bytes()[:4] == b"\x89PNG"

    curves = {name: joined(exp / name) for name in RUNS}
    # Default epochs: the last before the first switched row, five later, and the final one.
    first_switched = min(int(r["epoch"]) for c in curves.values() for r in c if r["switched"] == "1")
    final = max(int(c[-1]["epoch"]) for c in curves.values())
    epochs = sorted({first_switched - 1, first_switched + 4, final})
    assert epochs == [4, 9, 10]  # the fixture is built so all three are distinct

    variants = table(result.stdout, "variant")
    assert [v["label"] for v in variants] == ["`sparse`", "`d2s`", "`d2sr`"]  # the prefix is no variant
    for v in variants:
        label = v["label"].strip("`")
        assert v["variant"] == PAPER[label]
        names = [n for n in RUNS if n.rsplit("-s", 1)[0] == label]
        assert v["seeds"].startswith(f"{len(names)} (")
        for epoch in epochs:
            values = [float(r["test_success"]) for n in names for r in curves[n] if int(r["epoch"]) == epoch]
            mean, std = mean_std(v[f"success @ epoch {epoch}"])
            assert mean == pytest.approx(statistics.fmean(values), abs=5e-4)
            assert std == pytest.approx(statistics.pstdev(values), abs=5e-4)
            assert ("of" in v[f"success @ epoch {epoch}"]) == (len(values) < len(names))
    evaluation = json.loads((exp / "d2sr-s0" / "evaluation.json").read_text())
    by_label = {v["label"].strip("`"): v for v in variants}
    assert mean_std(by_label["d2sr"]["evaluate success"])[0] == pytest.approx(evaluation["success_rate"], abs=5e-4)
    assert by_label["sparse"]["evaluate success"] == "—"

    per_run = {r["run"].removesuffix(" (prefix)"): r for r in table(result.stdout, "run")}
    assert set(per_run) == set(RUNS) and per_run["prefix-s0"]["run"] == "prefix-s0 (prefix)"
    prefix_rows = rows(exp / "prefix-s0")
    for name in RUNS:
        own, whole, row = rows(exp / name), curves[name], per_run[name]
        train = yaml.safe_load((exp / name / "config.yaml").read_text())["train"]
        assert (row["method"], row["seed"]) == (train["method"], str(train["seed"]))
        assert row["epochs"] == f"{own[0]['epoch']}–{own[-1]['epoch']}"
        assert int(row["env steps"].replace(",", "")) == int(whole[-1]["env_steps"])
        total = float(whole[-1]["wall_time_s"])
        branched = bool(train.get("branch_from"))
        assert row["branched from"] == ("prefix-s0" if branched else "—")
        before = [float(r["wall_time_s"]) for r in prefix_rows if int(r["epoch"]) < int(own[0]["epoch"])]
        assert abs(seconds(row["wall time (with prefix)"]) - total) <= 0.5
        assert abs(seconds(row["wall time (own)"]) - (total - before[-1] if branched else total)) <= 0.5
        assert float(row["final test success"]) == pytest.approx(float(own[-1]["test_success"]), abs=5e-4)
    low, high = evaluation["ci95"]
    assert per_run["d2sr-s0"]["evaluate success"] == (
        f"{evaluation['success_rate']:.3f} [{low:.3f}, {high:.3f}] (n={evaluation['episodes']})"
    )


def test_epochs_option_picks_the_columns(exp: Path) -> None:
    text = report(exp, [7, 2])
    variants = {v["label"].strip("`"): v for v in table(text, "variant")}
    assert [k for k in variants["sparse"] if k.startswith("success @")] == ["success @ epoch 2", "success @ epoch 7"]
    # Epoch 2 of a branch is its prefix's epoch 2.
    prefix_2 = next(float(r["test_success"]) for r in rows(exp / "prefix-s0") if r["epoch"] == "2")
    assert mean_std(variants["d2sr"]["success @ epoch 2"])[0] == pytest.approx(prefix_2, abs=5e-4)


def test_joined_curve_is_prefix_first_without_duplicate_epochs(exp: Path) -> None:
    # The prefix trained past the branch point: its later rows are not the branch's.
    prefix_csv = exp / "prefix-s0" / "metrics.csv"
    extra = dict(rows(exp / "prefix-s0")[-1], epoch="5", test_success="0.99")
    with open(prefix_csv, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=list(extra)).writerow(extra)
    curve = read_run_curve(exp / "d2sr-s0")
    prefix, own = rows(exp / "prefix-s0"), rows(exp / "d2sr-s0")
    assert curve.prefix_rows == sum(int(r["epoch"]) < int(own[0]["epoch"]) for r in prefix) == 4
    assert list(curve.epoch) == list(range(1, int(own[-1]["epoch"]) + 1))  # 1..10, each once
    assert list(curve.test_success[:4]) == [float(r["test_success"]) for r in prefix[:4]]
    assert list(curve.env_steps[4:]) == [float(r["env_steps"]) for r in own]
    assert curve.switch_epoch == next(int(r["epoch"]) for r in own if r["switched"] == "1")
    # An unbranched run is its own metrics.csv.
    sparse = read_run_curve(exp / "sparse-s0")
    assert sparse.prefix_rows == 0 and sparse.prefix is None and len(sparse.epoch) == len(rows(exp / "sparse-s0"))


def test_prefix_is_found_beside_the_branch_else_as_given(tmp_path: Path) -> None:
    # A copy committed under docs/results/<exp>/: branch_from names a path that no longer exists.
    moved = Path(shutil.copytree(FIXTURE, tmp_path / "docs" / "results" / "exp"))
    given = yaml.safe_load((moved / "d2sr-s0" / "config.yaml").read_text())["train"]["branch_from"]
    assert not Path(given).exists()
    curve = read_run_curve(moved / "d2sr-s0")
    assert curve.prefix == moved / "prefix-s0" and curve.prefix_rows == 4

    # A prefix elsewhere with the same name: the copy beside the branch still wins (its own files).
    elsewhere = Path(shutil.copytree(FIXTURE / "prefix-s0", tmp_path / "elsewhere" / "prefix-s0"))
    first = rows(elsewhere)
    first[0]["test_success"] = "0.77"
    with open(elsewhere / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(first[0]))
        writer.writeheader()
        writer.writerows(first)
    config = yaml.safe_load((moved / "d2sr-s0" / "config.yaml").read_text())
    config["train"]["branch_from"] = str(elsewhere)
    (moved / "d2sr-s0" / "config.yaml").write_text(yaml.safe_dump(config))
    assert read_run_curve(moved / "d2sr-s0").prefix == moved / "prefix-s0"
    # Without a sibling, the path as written.
    shutil.rmtree(moved / "prefix-s0")
    curve = read_run_curve(moved / "d2sr-s0")
    assert curve.prefix == elsewhere and curve.test_success[0] == 0.77

    shutil.rmtree(elsewhere)
    with pytest.raises(ValueError, match="prefix-s0"):
        read_run_curve(moved / "d2sr-s0")


def test_prefix_runs_are_not_plotted_as_their_own_label(exp: Path, tmp_path: Path) -> None:
    all_runs = sorted(p for p in exp.iterdir() if p.is_dir())
    for x in ("epoch", "env_steps", "updates"):
        out = tmp_path / f"all-{x}.png"
        assert plot_runs(all_runs, out, x=x) == {"D2S": 1, "D2SR": 1, "Sparse": 2}
        assert out.read_bytes()[:4] == b"\x89PNG"
    # Grouping by the config's method (the experiment command's way) skips it too.
    assert plot_runs(all_runs, tmp_path / "m.png", label_by="method") == {"D2S": 1, "D2SR": 1, "Sparse": 2}
    # Alone, nothing branches from it, so it is a run like any other.
    assert plot_runs([exp / "prefix-s0"], tmp_path / "p.png") == {"prefix": 1}


def test_one_run_curves_are_written(exp: Path, tmp_path: Path) -> None:
    plot_run(exp / "d2sr-s0", tmp_path / "branch.png", title="d2sr-s0")
    plot_curve(exp / "d2sr-s0" / "metrics.csv", tmp_path / "own.png")
    for name in ("branch.png", "own.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".png") == ["branch.png", "own.png"]  # no tmp left


def test_the_updates_axis_is_the_learners_count_joined_to_the_prefix(exp: Path) -> None:
    """`--x updates`: a warm-up's compute shows on it, where env steps stand still."""
    from d2sr.analysis.plots import x_values

    curve = read_run_curve(exp / "d2sr-s0")
    want = [float(r["updates"]) for r in joined(exp / "d2sr-s0")]
    assert list(x_values(curve, "updates")) == want and list(x_values(curve, "epoch")) == list(curve.epoch)


def png_height(path: Path) -> int:
    return int.from_bytes(path.read_bytes()[20:24], "big")  # the IHDR chunk's height


def test_the_sample_quality_indicators_get_a_second_panel(exp: Path, tmp_path: Path) -> None:
    """Runs recorded with the replay's indicators are drawn with a panel of them under the curve
    (the branch's prefix has none: its rows are NaN there); runs recorded before keep one panel."""
    branch = exp / "d2sr-s0"
    plot_run(branch, tmp_path / "before.png")
    plot_runs([exp / "prefix-s0", branch], tmp_path / "group-before.png")
    table = rows(branch)
    for i, row in enumerate(table):
        row.update(moved_episodes=str(10 * i), reached_episodes=str(2 * i), epoch_moved="10", epoch_reached="2")
    with open(branch / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    curve = read_run_curve(branch)
    n = curve.prefix_rows
    assert (
        n > 0 and np.isnan(curve.reached[:n]).all() and list(curve.reached[n:]) == [2.0 * i for i in range(len(table))]
    )
    assert curve.has_quality and not read_run_curve(exp / "prefix-s0").has_quality
    plot_run(branch, tmp_path / "after.png")
    plot_runs([exp / "prefix-s0", branch], tmp_path / "group-after.png")
    assert png_height(tmp_path / "after.png") > 1.3 * png_height(tmp_path / "before.png")
    assert png_height(tmp_path / "group-after.png") > 1.3 * png_height(tmp_path / "group-before.png")


def test_labels_are_named_after_their_method_and_sorted_after_the_paper_s() -> None:
    # A variant named after its method reads as the paper writes it, in tables, legends and tests.
    names = {label: display_name(label) for label in ("d2sr", "d2s-recompute", "d2sr-warmup", "d2sr-r1", "no-noise")}
    assert names == {
        "d2sr": "D2SR",
        "d2s-recompute": "D2S+Sparse Reward",
        "d2sr-warmup": "D2SR-warmup",
        "d2sr-r1": "D2SR-r1",
        "no-noise": "no-noise",
    }
    order = sorted(["D2SR-warmup", "Sparse", "D2SR", "D2SR-samples", "Dense"], key=group_order)
    assert order == ["Dense", "Sparse", "D2SR", "D2SR-samples", "D2SR-warmup"]


def test_report_errors(exp: Path, tmp_path: Path) -> None:
    result = d2sr("report", str(tmp_path / "missing"))
    assert result.returncode == 2 and "no such directory" in result.stderr
    (tmp_path / "empty" / "not-a-run").mkdir(parents=True)
    result = d2sr("report", str(tmp_path / "empty"))
    assert result.returncode == 2 and "no run directories" in result.stderr
    result = d2sr("report", str(exp), "--epochs", "4,x")
    assert result.returncode == 2 and "--epochs" in result.stderr

    # A run that has not written metrics yet is left out, with a warning, and said so.
    (exp / "d2sr-s1").mkdir()
    shutil.copy(exp / "d2sr-s0" / "config.yaml", exp / "d2sr-s1" / "config.yaml")
    result = d2sr("report", str(exp))
    assert result.returncode == 0, result.stderr
    assert "WARNING" in result.stderr and "d2sr-s1" in result.stderr
    assert "Left out: d2sr-s1 (no metrics.csv)" in result.stdout
    assert "d2sr-s1" not in {r["run"] for r in table(result.stdout, "run")}

    # A branch whose prefix is gone is an error naming the prefix.
    shutil.rmtree(exp / "prefix-s0")
    result = d2sr("report", str(exp))
    assert result.returncode == 1 and "prefix-s0" in result.stderr and "missing" in result.stderr


def test_report_is_a_d2sr_command_with_help() -> None:
    result = d2sr("report", "--help")
    assert result.returncode == 0 and "Examples" in result.stdout
    assert "report" in d2sr("--help").stdout


def test_curve_arrays_are_numeric(exp: Path) -> None:
    curve = read_run_curve(exp / "d2s-s0")  # a CSV with columns added after CSV_FIELDS
    assert curve.wall_time_s is not None and not np.isnan(curve.wall_time_s).any()
    assert np.all(np.diff(curve.env_steps) > 0) and np.all(np.diff(curve.wall_time_s) > 0)


def test_switch_and_reset_epochs_are_reported_per_run(exp: Path) -> None:
    # A plateau run: trained from scratch, switched after epoch 3, reset again after epochs 6 and 9.
    run = Path(shutil.copytree(exp / "sparse-s0", exp / "d2sr-plateau-resets-s0"))
    table_rows = rows(run)
    for r in table_rows:
        epoch = int(r["epoch"])
        r.update(phase="sparse" if epoch > 3 else "dense", switched="1" if epoch > 3 else "0")
        r["trigger"] = {3: "plateau", 6: "reset 2", 9: "reset 3"}.get(epoch, "")
    with open(run / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table_rows[0]))
        writer.writeheader()
        writer.writerows(table_rows)
    config = yaml.safe_load((run / "config.yaml").read_text())
    config["train"].update(method="d2sr", switch_trigger="plateau", resets=3)
    (run / "config.yaml").write_text(yaml.safe_dump(config))

    text = report(exp)
    per_run = {r["run"].removesuffix(" (prefix)"): r for r in table(text, "run")}
    assert (
        per_run["d2sr-plateau-resets-s0"]["switched after"],
        per_run["d2sr-plateau-resets-s0"]["reset again after"],
    ) == ("3", "6, 9")
    # The branches switched after the prefix's last epoch (4), the sparse runs never.
    assert per_run["d2sr-s0"]["switched after"] == "4" and per_run["d2sr-s0"]["reset again after"] == "—"
    assert per_run["sparse-s1"]["switched after"] == "—"
    assert per_run["prefix-s0"]["switched after"] == "—"
    # The header names the odd switch epoch beside the common one.
    assert "switch after epoch 4 (most runs; also 3, see Runs)" in text
    assert (exp / "exp.png").read_bytes()[:4] == b"\x89PNG"


def test_commits_are_shown_per_run_and_mixed_code_is_flagged(exp: Path) -> None:
    def record(run: str, *commits: str | None, dirty: bool = False) -> None:
        path = exp / run / "config.yaml"
        data = yaml.safe_load(path.read_text())
        data["provenance"] = [{"start": i, "git_commit": c, "git_dirty": dirty} for i, c in enumerate(commits)]
        path.write_text(yaml.safe_dump(data))

    a, b = "a" * 40, "b" * 40
    for run in ("prefix-s0", "d2sr-s0", "d2s-s0", "sparse-s0", "sparse-s1"):
        record(run, a)
    text = report(exp)
    runs = {r["run"].removesuffix(" (prefix)"): r for r in table(text, "run")}
    assert runs["d2sr-s0"]["commit"] == f"`{a[:12]}`" and "Mixed code" not in text

    record("sparse-s1", a, b, dirty=True)  # resumed from another commit, with uncommitted changes
    text = report(exp)
    runs = {r["run"].removesuffix(" (prefix)"): r for r in table(text, "run")}
    assert runs["sparse-s1"]["commit"] == f"`{a[:12]}+dirty`, `{b[:12]}+dirty`"
    assert "**Mixed code:** these runs came from 3 commits" in text

    (exp / "d2s-s0" / "config.yaml").write_text(
        yaml.safe_dump(
            {k: v for k, v in yaml.safe_load((exp / "d2s-s0" / "config.yaml").read_text()).items() if k != "provenance"}
        )
    )
    text = report(exp)
    assert "and 1 from a commit not recorded (d2s-s0)" in text
    assert {r["run"]: r["commit"] for r in table(text, "run")}["d2s-s0"] == "—"


COMPARISON = Path(__file__).parent / "fixtures" / "comparison"


def _iqm(values: list[float]) -> float:
    """The mean of the middle half: a quarter of the scores cut from each end (none of three)."""
    ordered = sorted(values)
    cut = len(ordered) // 4
    return statistics.mean(ordered[cut : len(ordered) - cut])


def _welch_greater(x: list[float], y: list[float]) -> float:
    from scipy.stats import t as student_t

    vx, vy = statistics.variance(x) / len(x), statistics.variance(y) / len(y)
    t = (statistics.mean(x) - statistics.mean(y)) / (vx + vy) ** 0.5
    df = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    return float(student_t.sf(t, df))


def _exact_permutation_greater(x: list[float], y: list[float]) -> float:
    from itertools import combinations

    pooled, observed = x + y, statistics.mean(x) - statistics.mean(y)
    splits = list(combinations(range(len(pooled)), len(x)))
    as_large = 0
    for chosen in splits:
        a = [pooled[i] for i in chosen]
        b = [pooled[i] for i in range(len(pooled)) if i not in chosen]
        as_large += statistics.mean(a) - statistics.mean(b) >= observed - 1e-12
    return as_large / len(splits)


def _interval(cell: str) -> tuple[float, float, float]:
    point, low, high = re.match(r"^([-+\d.]+) \[([-\d.]+), ([-\d.]+)\]$", cell).groups()  # type: ignore[union-attr]
    return float(point), float(low), float(high)


def test_the_comparison_statistics_match_an_independent_computation(tmp_path: Path) -> None:
    exp = Path(shutil.copytree(COMPARISON, tmp_path / "cmp"))
    text = report(exp)
    scores = {
        name: [json.loads((exp / f"{label}-s{s}" / "evaluation.json").read_text())["success_rate"] for s in seeds]
        for name, label, seeds in (
            ("D2SR", "d2sr", range(3)),
            ("Sparse", "sparse", range(3)),
            ("Dense", "dense", range(2)),
        )
    }
    methods = {r["method"]: r for r in table(text, "method")}
    assert set(methods) == set(scores)
    for name, values in scores.items():
        mean, low, high = _interval(methods[name]["mean [95 % CI]"])
        assert mean == pytest.approx(statistics.mean(values), abs=5e-4) and low <= mean <= high
        assert min(values) - 1e-9 <= low and high <= max(values) + 1e-9  # a bootstrap mean stays within the scores
        iqm, low, high = _interval(methods[name]["IQM [95 % CI]"])
        assert iqm == pytest.approx(_iqm(values), abs=5e-4) and low <= iqm <= high
        assert methods[name]["per seed"] == ", ".join(f"s{i}: {v:.2f}" for i, v in enumerate(values))

    versus = {r["comparison"]: r for r in table(text, "comparison")}
    assert set(versus) == {"D2SR vs Sparse", "D2SR vs Dense"}
    for other in ("Sparse", "Dense"):
        x, y = scores["D2SR"], scores[other]
        row = versus[f"D2SR vs {other}"]
        pairs = [(a > b) + 0.5 * (a == b) for a in x for b in y]
        poi, low, high = _interval(row["P(improvement) [95 % CI]"])
        assert poi == pytest.approx(statistics.mean(pairs), abs=5e-4) and low <= poi <= high
        diff, low, high = _interval(row["difference in means [95 % CI]"])
        assert diff == pytest.approx(statistics.mean(x) - statistics.mean(y), abs=5e-4) and low < diff < high
        assert float(row["Welch p"]) == pytest.approx(_welch_greater(x, y), abs=5e-4)
        assert float(row["permutation p"]) == pytest.approx(_exact_permutation_greater(x, y), abs=5e-4)
    assert float(versus["D2SR vs Sparse"]["permutation p"]) == pytest.approx(1 / 20, abs=5e-4)  # the best of 20 splits

    reached = {r["run directory"]: r for r in table(text, "run directory")}
    for run_dir in sorted(p for p in exp.iterdir() if p.is_dir()):
        curve = rows(run_dir)
        success = [float(r["test_success"]) for r in curve]
        for threshold, column in ((0.5, "reaches 0.5 at"), (0.9, "reaches 0.9 at")):
            means = [statistics.mean(success[i - 4 : i + 1]) for i in range(4, len(success))]
            first = next((i + 4 for i, m in enumerate(means) if m >= threshold - 1e-12), None)
            want = (
                f"{int(curve[first]['env_steps']):,}"
                if first is not None
                else f"not by {int(curve[-1]['env_steps']):,}"
            )
            assert reached[run_dir.name][column] == want, (run_dir.name, column)
    assert "40 updates of batch 256 per episode" in text


def test_one_seed_has_no_interval_over_seeds() -> None:
    from d2sr.analysis.comparison import method_scores, versus

    one, two = method_scores({"D2SR": [0.95], "Sparse": [0.2, 0.4]})
    assert one.mean == 0.95 and all(math.isnan(v) for v in (*one.mean_ci, *one.iqm_ci))
    assert not any(math.isnan(v) for v in (*two.mean_ci, *two.iqm_ci)) and two.mean_ci[0] < two.mean_ci[1]
    against = versus("D2SR", [0.95], "Sparse", [0.2, 0.4])
    assert against.probability_of_improvement == 1.0 and all(math.isnan(v) for v in against.poi_ci)


def test_the_intervals_are_the_same_at_every_regeneration_and_leave_numpys_state_alone() -> None:
    """rliable's bootstrap draws its resamples from numpy's global generator (the random_state it
    takes is not used for them): the report seeds that generator for its bootstraps, so five seeds
    a side, whose intervals depend on the draws, print the same intervals from any state."""
    from d2sr.analysis.comparison import method_scores, versus

    groups = {"D2SR": [0.95, 0.98, 0.99, 0.97, 0.90], "Sparse": [0.19, 0.07, 0.96, 0.05, 0.21]}  # overlapping
    results = []
    for state in (1, 2):
        np.random.seed(state)  # whatever ran before the report in this process
        results.append((method_scores(groups), versus("D2SR", groups["D2SR"], "Sparse", groups["Sparse"])))
        assert np.random.random() == np.random.RandomState(state).random()  # the caller's stream goes on
    assert results[0] == results[1]
    (d2sr, _), against = results[0]
    assert d2sr.iqm_ci[0] < d2sr.iqm < d2sr.iqm_ci[1] and against.poi_ci[0] < against.poi_ci[1]


def test_the_bootstraps_statistics_are_rliables_own() -> None:
    """The report's IQM and probability of improvement, computed in numpy, are rliable's values
    on every kind of input the report sees: ties (success rates in steps of 0.01, a method at the
    floor), unequal seed counts, one seed, identical methods, and several tasks."""
    from rliable import metrics

    from d2sr.analysis.comparison import interquartile_mean, probability_of_improvement

    rng = np.random.default_rng(7)
    for _ in range(200):
        runs_x, runs_y, tasks = rng.integers(1, 8), rng.integers(1, 8), rng.integers(1, 4)
        x = rng.integers(0, 5, (runs_x, tasks)) / 4  # few distinct values: many ties
        y = rng.integers(0, 5, (runs_y, tasks)) / 4
        assert interquartile_mean(x) == pytest.approx(metrics.aggregate_iqm(x), abs=1e-12)
        assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y), abs=1e-12)
        assert probability_of_improvement(x, x) == 0.5 == metrics.probability_of_improvement(x, x)
    floor, learned = np.array([[0.05], [0.05], [0.05]]), np.array([[0.99], [0.95], [0.98]])
    assert probability_of_improvement(learned, floor) == 1.0 and probability_of_improvement(floor, learned) == 0.0


def _first_recovered(success: list[float], after_row: int, threshold: float = 0.5) -> int | None:
    """The test's own search: the first row whose five-epoch trailing mean, of epochs past the
    switch only, is >= threshold."""
    for i in range(after_row + 5, len(success)):
        if statistics.mean(success[i - 4 : i + 1]) >= threshold - 1e-12:
            return i
    return None


def _write_rows(run_dir: Path, csv_rows: list[dict[str, str]]) -> None:
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(csv_rows[0]))
        writer.writeheader()
        writer.writerows(csv_rows)


def test_the_recovery_after_the_switch_matches_the_csvs(tmp_path: Path) -> None:
    exp = Path(shutil.copytree(COMPARISON, tmp_path / "cmp"))
    # One run with the learner's update counts and a warm-up of 1,000 updates at its reset.
    csv_rows = rows(exp / "d2sr-s1")
    for r in csv_rows:
        epoch = int(r["epoch"])
        r["warmup_updates"] = "0" if epoch <= 4 else "1000"
        r["updates"] = str(2000 * epoch + (1000 if epoch > 4 else 0))
    _write_rows(exp / "d2sr-s1", csv_rows)
    # A Sparse run of today's learner writes warmup_updates 0: it never resets, so it has no warm-up.
    _write_rows(exp / "sparse-s0", [{**r, "warmup_updates": "0"} for r in rows(exp / "sparse-s0")])
    # One that switched later, after a dense phase above the threshold, and collapsed at the
    # switch: windows reaching back into the dense epochs would call it recovered at once.
    late = [0.9] * 6 + [0.0, 0.0, 0.6, 0.7, 0.8, 0.9]
    csv_rows = rows(exp / "d2sr-s2")
    for r, success in zip(csv_rows, late, strict=True):
        r["test_success"], r["switched"] = str(success), str(int(int(r["epoch"]) > 6))
    _write_rows(exp / "d2sr-s2", csv_rows)

    text = report(exp)
    after = {r["run directory"]: r for r in table(text, "run directory", "epochs to 0.5")}
    assert set(after) == {p.name for p in exp.iterdir() if p.is_dir()}
    assert after["d2sr-s2"]["switched after"] == "6" and after["d2sr-s2"]["epochs to 0.5"] == "6"  # epoch 12
    recovered: dict[str, list[int]] = {}
    for run_dir in sorted(p for p in exp.iterdir() if p.is_dir()):
        curve = rows(run_dir)
        switched = [i for i, r in enumerate(curve) if r["switched"] == "1"]
        base = switched[0] - 1 if switched else 3  # a run that never switched counts from the experiment's (epoch 4)
        row = after[run_dir.name]
        assert row["switched after"] == (curve[base]["epoch"] if switched else "— (counted from 4)")
        if not switched:
            assert row["warm-up updates"] == "—"  # a run that never reset has no warm-up, not 0 of one
        first = _first_recovered([float(r["test_success"]) for r in curve], base)
        if first is None:
            assert row["epochs to 0.5"] == f"not in {len(curve) - 1 - base}" and row["env steps"] == "—"
            continue
        recovered.setdefault(run_dir.name.split("-s")[0], []).append(first - base)
        assert row["epochs to 0.5"] == str(first - base)
        assert row["env steps"] == f"{int(curve[first]['env_steps']) - int(curve[base]['env_steps']):,}"
        if "updates" in curve[0]:
            assert row["updates"] == f"{int(curve[first]['updates']) - int(curve[base]['updates']):,}"
            assert row["warm-up updates"] == "1,000"
        else:
            assert row["updates"] == "—" and row["warm-up updates"] == "—"
    assert recovered["d2sr"] and "sparse" not in recovered  # the fixture is built so
    assert after["d2sr-s1"]["updates"] != "—"

    methods = {r["method"]: r for r in table(text, "method", "band after the switch")}
    for name, label, seeds in (("D2SR", "d2sr", 3), ("Sparse", "sparse", 3), ("Dense", "dense", 2)):
        successes = [[float(r["test_success"]) for r in rows(exp / f"{label}-s{s}")][4:] for s in range(seeds)]
        band = statistics.mean(statistics.pstdev(at) for at in zip(*successes, strict=True))
        width, epochs = methods[name]["band after the switch"].split(" ", 1)
        assert float(width) == pytest.approx(band, abs=5e-4) and epochs == "(epochs 5–12)"
        assert methods[name]["recovered"] == f"{len(recovered.get(label, []))} of {seeds}"
        assert methods[name]["epochs to recover"] == (", ".join(map(str, sorted(recovered.get(label, [])))) or "—")


def test_a_branch_recovers_on_its_curve_joined_to_its_prefix(exp: Path) -> None:
    text = report(exp)
    after = {r["run directory"]: r for r in table(text, "run directory", "epochs to 0.5")}
    for name in ("d2sr-s0", "d2s-s0"):
        curve = joined(exp / name)
        base = next(i for i, r in enumerate(curve) if r["switched"] == "1") - 1
        assert after[name]["switched after"] == curve[base]["epoch"] == "4"  # the prefix's last epoch
        first = _first_recovered([float(r["test_success"]) for r in curve], base)
        want = str(first - base) if first is not None else f"not in {len(curve) - 1 - base}"
        assert after[name]["epochs to 0.5"] == want, name


def test_a_moving_mean_of_exactly_the_threshold_reaches_it() -> None:
    from d2sr.analysis.comparison import first_reaching_row

    # 75 of 150 test episodes over five epochs of 30 is one half, though numpy's mean of these
    # five rates is 0.4999999999999999.
    tied = np.array([k / 30 for k in (6, 26, 14, 17, 12)])
    assert tied.mean() < 0.5 and first_reaching_row(tied, 0.5) == 4
    assert first_reaching_row(tied, 0.51) is None
    assert first_reaching_row(np.array([1.0, 1.0, 1.0, 1.0]), 0.5) is None  # no full window yet


def test_the_band_leaves_out_epochs_one_seed_tested_and_counts_a_repeated_epoch_once() -> None:
    from d2sr.analysis.comparison import band_width

    epochs = np.array([1, 2, 3, 4])
    a = (epochs, np.array([0.0, 0.2, np.nan, 0.4]))
    b = (epochs, np.array([0.0, 0.6, 0.8, 0.0]))
    band = band_width([a, b], after_epoch=1)
    assert band.width == pytest.approx(statistics.mean([0.2, 0.2])) and (band.first, band.last) == (2, 4)
    repeated = (np.array([1, 2, 2, 3, 4]), np.array([0.0, 0.9, 0.2, 0.5, 0.4]))  # a resume wrote epoch 2 again
    assert band_width([repeated, b], after_epoch=1).width == pytest.approx(statistics.mean([0.2, 0.15, 0.2]))
    assert math.isnan(band_width([b], after_epoch=1).width)


def test_variants_and_seeds_pick_the_runs_and_bring_their_prefixes(exp: Path, tmp_path: Path) -> None:
    out = tmp_path / "picked"
    result = d2sr("report", str(exp), "--variants", "d2sr", "sparse", "--seeds", "1,0-0", "--out", str(out))
    assert result.returncode == 0, result.stderr
    runs = {r["run"] for r in table(result.stdout, "run")}
    assert runs == {"prefix-s0 (prefix)", "d2sr-s0", "sparse-s0", "sparse-s1"}  # no d2s-s0; d2sr-s0's prefix
    assert "selected: variants d2sr, sparse; seeds 0, 1" in result.stdout
    assert (out / "report.md").read_text() == result.stdout and (out / "exp.png").is_file()
    assert not (exp / "report.md").exists()  # the folder's own files untouched

    only = d2sr("report", str(exp), "--seeds", "1", "--out", str(out))
    assert only.returncode == 0, only.stderr
    assert {r["run"] for r in table(only.stdout, "run")} == {"sparse-s1"}

    # --finished: sparse-s1 is still running (9 of its 10 epochs), so it is left out.
    done = d2sr("report", str(exp), "--finished", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert {r["run"] for r in table(done.stdout, "run")} == {"prefix-s0 (prefix)", "d2sr-s0", "d2s-s0", "sparse-s0"}
    assert "selected: finished runs" in done.stdout

    # A prefix is no variant: without a chosen branch it is left out, not shown as "prefix".
    alone = d2sr("report", str(exp), "--variants", "sparse", "--out", str(out))
    assert {r["run"] for r in table(alone.stdout, "run")} == {"sparse-s0", "sparse-s1"}, alone.stderr
    for branch in ("d2sr-s0", "d2s-s0"):  # both still running now: the finished prefix stays out too
        config = exp / branch / "config.yaml"
        config.write_text(config.read_text().replace("epochs: 10", "epochs: 11"))
    done = d2sr("report", str(exp), "--finished", "--out", str(out))
    assert {r["run"] for r in table(done.stdout, "run")} == {"sparse-s0"}, done.stderr

    for args, says in (
        (["--variants", "d2sr", "nope"], f"--variants nope: {exp} has d2s, d2sr, prefix, sparse"),
        (["--seeds", "7"], "--seeds 7: no run directory"),
        (["--seeds", "1-x"], "--seeds takes whole numbers and ranges"),
    ):
        bad = d2sr("report", str(exp), *args, "--out", str(out))
        assert bad.returncode == 2 and says in bad.stderr, (args, bad.stderr)


def test_a_variant_beyond_the_paper_is_tested_against_d2sr_and_sparse(tmp_path: Path) -> None:
    exp = Path(shutil.copytree(COMPARISON, tmp_path / "cmp"))
    warm = [0.95, 0.7, 0.9]
    for seed, success in enumerate(warm):
        run_dir = Path(shutil.copytree(exp / f"d2sr-s{seed}", exp / f"d2sr-warmup-s{seed}"))
        evaluation = json.loads((run_dir / "evaluation.json").read_text())
        (run_dir / "evaluation.json").write_text(json.dumps({**evaluation, "success_rate": success}))
    text = report(exp)
    versus = {r["comparison"]: r for r in table(text, "comparison")}
    assert set(versus) == {"D2SR vs Sparse", "D2SR vs Dense", "D2SR-warmup vs D2SR", "D2SR-warmup vs Sparse"}
    for other, label in (("D2SR", "d2sr"), ("Sparse", "sparse")):
        theirs = [json.loads((exp / f"{label}-s{s}" / "evaluation.json").read_text())["success_rate"] for s in range(3)]
        row = versus[f"D2SR-warmup vs {other}"]  # H1: the variant is better
        diff, _, _ = _interval(row["difference in means [95 % CI]"])
        assert diff == pytest.approx(statistics.mean(warm) - statistics.mean(theirs), abs=5e-4)
        assert float(row["Welch p"]) == pytest.approx(_welch_greater(warm, theirs), abs=5e-4)
        assert float(row["permutation p"]) == pytest.approx(_exact_permutation_greater(warm, theirs), abs=5e-4)


def _exact_sign_flip_less(differences: list[float]) -> float:
    """The test's own sign-flip test: the share of the 2^n sign flips whose mean is as low as the observed."""
    from itertools import product

    observed = statistics.mean(differences)
    flips = list(product((1, -1), repeat=len(differences)))
    low = sum(
        statistics.mean(s * d for s, d in zip(signs, differences, strict=True)) <= observed + 1e-9 for signs in flips
    )
    return low / len(flips)


def test_the_paired_sign_flip_test_is_exact() -> None:
    from d2sr.analysis.comparison import paired_permutation_p

    rng = np.random.default_rng(3)
    for n in (2, 3, 5):
        for _ in range(20):
            x, y = rng.integers(0, 40, n) * 2500.0, rng.integers(0, 40, n) * 2500.0  # env steps: many ties
            assert paired_permutation_p(x, y) == pytest.approx(_exact_sign_flip_less(list(x - y)), abs=1e-12)
    assert paired_permutation_p([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]) == pytest.approx(1 / 8)  # three pairs: at best 1/8
    assert math.isnan(paired_permutation_p([1.0], [2.0]))
    with pytest.raises(ValueError, match="differ in length"):
        paired_permutation_p([1.0, 2.0], [1.0])


def test_a_variant_is_held_against_d2sr_seed_by_seed_from_the_runs_start(tmp_path: Path) -> None:
    """Seed 0's variant recovers sooner than D2SR's, seed 1's at the same epoch with a warm-up's
    extra updates, seed 2's never: the table pairs the seeds, leaves seed 2 out of the test, and
    counts env steps and updates from each run's start."""
    exp = Path(shutil.copytree(COMPARISON, tmp_path / "cmp"))
    after_switch = {0: [0.6, 0.7, 0.9, 0.9, 0.9, 1.0, 1.0, 1.0], 2: [0.0] * 8}  # seed 1: D2SR's own curve
    slow = [0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0]  # D2SR seed 0: two epochs later than its variant
    for seed in range(3):
        reference = [
            {**r, "updates": str(2000 * int(r["epoch"]))}
            | ({"test_success": str(slow[i - 4])} if seed == 0 and r["switched"] == "1" else {})
            for i, r in enumerate(rows(exp / f"d2sr-s{seed}"))
        ]
        _write_rows(exp / f"d2sr-s{seed}", reference)
        variant = []
        for i, r in enumerate(rows(exp / f"d2sr-s{seed}")):
            switched = r["switched"] == "1"
            success = after_switch[seed][i - 4] if switched and seed in after_switch else r["test_success"]
            variant.append({**r, "test_success": str(success), "updates": str(int(r["updates"]) + 1000 * switched)})
        run_dir = Path(shutil.copytree(exp / f"d2sr-s{seed}", exp / f"d2sr-warmup-s{seed}"))
        _write_rows(run_dir, variant)

    text = report(exp)
    found = {r["measure"]: r for r in table(text, "comparison", "sign-flip p")}
    assert set(found) == {"env steps", "updates"}
    for measure, column in (("env steps", "env_steps"), ("updates", "updates")):
        differences, cells = [], []
        for seed in range(3):
            totals = []
            for label in ("d2sr-warmup", "d2sr"):
                curve = rows(exp / f"{label}-s{seed}")
                first = _first_recovered([float(r["test_success"]) for r in curve], 3)  # switched after epoch 4
                totals.append(None if first is None else int(curve[first][column]))
            if None in totals:
                cells.append(f"s{seed}: — (D2SR-warmup not recovered)")
                continue
            differences.append(totals[0] - totals[1])
            cells.append(f"s{seed}: {totals[0] - totals[1]:+,}")
        row = found[measure]
        assert row["comparison"] == "D2SR-warmup vs D2SR" and row["seeds paired"] == "2 of 3"
        assert row["per seed (variant - D2SR)"] == "; ".join(cells)
        assert row["mean difference"] == f"{statistics.mean(differences):+,.0f}"
        assert float(row["sign-flip p"]) == pytest.approx(_exact_sign_flip_less(differences), abs=5e-5)
    assert found["env steps"]["per seed (variant - D2SR)"].startswith("s0: -")  # the fixture is built so
    assert found["updates"]["per seed (variant - D2SR)"].split("; ")[1] == "s1: +1,000"  # the warm-up's
    # The paper's own methods are not held against D2SR seed by seed: only variants beyond it.
    assert not any(r["comparison"].startswith(("Sparse", "Dense")) for r in table(text, "comparison", "sign-flip p"))

    # A run of older code has no updates column: its seed is paired on env steps, and on updates
    # it is said to be unrecorded, not unrecovered.
    _write_rows(exp / "d2sr-s1", [{k: v for k, v in r.items() if k != "updates"} for r in rows(exp / "d2sr-s1")])
    again = {r["measure"]: r for r in table(report(exp), "comparison", "sign-flip p")}
    assert again["env steps"]["seeds paired"] == "2 of 3" and again["updates"]["seeds paired"] == "1 of 3"
    assert again["updates"]["per seed (variant - D2SR)"].split("; ")[1] == "s1: — (D2SR not recorded)"
