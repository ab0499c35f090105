"""`d2sr report DIR`: an experiment folder's figure and tables, every number read from its run
directories (config.yaml, metrics.csv, evaluation.json), none typed in.

Writes DIR/<DIR name>.png (as `d2sr plot`) and DIR/report.md, and prints the markdown. A run
directory is a subfolder with a config.yaml; one without metrics (yet) is skipped with a
warning, so a report of a half-finished experiment still covers what has finished. A branch
whose prefix run is missing, or a file that cannot be read, is an error (exit 1).
"""

from __future__ import annotations

import logging
import math
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from d2sr.cli.plot import (
    X_LABELS,
    Reference,
    XAxis,
    display_name,
    group_order,
    plot_runs,
    run_label,
    run_seed,
)
from d2sr.core import atomic_file, provenance
from d2sr.core import run_dir as run_files
from d2sr.core.config import ConfigError, parse_command
from d2sr.core.logs import one_line, setup_logging
from d2sr.core.methods import METHODS
from d2sr.core.run_dir import CONFIG_FILE, EVALUATION_FILE, METRICS_FILE, Curve, read_config, read_run_curve

log = logging.getLogger("d2sr.report")

REPORT_FILE = "report.md"
SOON_AFTER = 5
"""The default middle column: this many epochs after the last dense epoch."""


@dataclass
class Evaluation:
    """A run's evaluation.json (written by `d2sr evaluate`)."""

    success_rate: float
    ci95: tuple[float, float] | None
    episodes: int | None
    mean_final_distance: float | None


@dataclass
class Run:
    """One run directory as the report sees it."""

    run_dir: Path
    train: dict[str, Any]
    """config.yaml's train table."""
    curve: Curve
    """metrics.csv joined to the prefix's (see read_run_curve)."""
    evaluation: Evaluation | None
    is_prefix: bool = False
    """Another run of the folder branches from this one."""
    commits: tuple[str, ...] = ()
    """The commits its starts ran (provenance.commits); empty for a run from before they were recorded."""

    @property
    def name(self) -> str:
        return self.run_dir.name

    @property
    def label(self) -> str:
        return run_label(self.run_dir)

    @property
    def own(self) -> slice:
        """The rows of this run's own metrics.csv within its joined curve."""
        return slice(self.curve.prefix_rows, None)


@dataclass
class Experiment:
    experiment_dir: Path
    runs: list[Run]
    skipped: list[str]
    """Run directories left out, with why."""
    select: Selection | None = None
    """The variants and seeds the report was asked for (None: the whole folder)."""

    @property
    def variants(self) -> dict[str, list[Run]]:
        """The non-prefix runs by variant label, in label order."""
        groups: dict[str, list[Run]] = defaultdict(list)
        for run in self.runs:
            if not run.is_prefix:
                groups[run.label].append(run)
        return dict(sorted(groups.items(), key=lambda item: group_order(display_name(item[0]))))


def run_dirs(experiment_dir: Path) -> list[Path]:
    """The subfolders of `experiment_dir` that hold a config.yaml, by name."""
    return sorted(p for p in Path(experiment_dir).iterdir() if p.is_dir() and (p / CONFIG_FILE).is_file())


def read_evaluation(path: Path) -> Evaluation:
    """evaluation.json; ValueError naming the file when it is unreadable or has no success_rate."""
    try:
        data = run_files.read_json(path)
        if data is None:
            raise FileNotFoundError("no such file")
        ci = data.get("ci95")
        return Evaluation(
            success_rate=float(data["success_rate"]),
            ci95=(float(ci[0]), float(ci[1])) if ci is not None else None,
            episodes=int(data["episodes"]) if data.get("episodes") is not None else None,
            mean_final_distance=(
                float(data["mean_final_distance"]) if data.get("mean_final_distance") is not None else None
            ),
        )
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as err:
        raise ValueError(f"{path}: not a d2sr evaluation ({one_line(err)})") from None


def has_finished(run_dir: Path) -> bool:
    """Whether the run trained the epochs its config.yaml plans (train.epochs)."""
    planned = (read_config(run_dir).get("train") or {}).get("epochs")
    return bool(planned) and run_files.trained_epochs(run_dir) >= int(planned)


@dataclass(frozen=True)
class Selection:
    """Which runs of a folder a report covers: variant labels and seeds (None: all), as the
    run directories are named (<label>-s<seed>). A selected branch brings its prefix along."""

    labels: frozenset[str] | None = None
    seeds: frozenset[int] | None = None
    finished: bool = False
    """Only runs that trained all their epochs (config.yaml's train.epochs): a report of an
    experiment still running that shows no half-trained run."""

    def describe(self) -> str:
        """'finished runs; variants a, b; seeds 1, 2, 3', for the report's first lines."""
        parts = ["finished runs"] if self.finished else []
        if self.labels is not None:
            parts.append("variants " + ", ".join(sorted(self.labels)))
        if self.seeds is not None:
            parts.append("seeds " + ", ".join(map(str, sorted(self.seeds))))
        return "; ".join(parts)

    def __call__(self, dirs: list[Path]) -> list[Path]:
        # Each folder's prefix, read once (a missing one is collect's error, should its branch be chosen).
        source_of: dict[Path, Path] = {}
        for d in dirs:
            try:
                source = run_files.branch_source(d)
            except ValueError:
                continue
            if source is not None:
                source_of[d.resolve()] = source.resolve()
        # A prefix is no variant: it comes along with a chosen branch, or not at all.
        prefixes = set(source_of.values())
        chosen = [
            d.resolve()
            for d in dirs
            if d.resolve() not in prefixes
            and (self.labels is None or run_label(d) in self.labels)
            and (self.seeds is None or run_seed(d) in self.seeds)
            and (not self.finished or has_finished(d))
        ]
        kept = set(chosen)
        for d in chosen:  # and the prefixes they continue, however deep, within the folder
            while (d := source_of.get(d)) is not None and d not in kept:
                kept.add(d)
        return [d for d in dirs if d.resolve() in kept]


def collect(experiment_dir: Path, select: Selection | None = None) -> Experiment:
    """Every run directory under `experiment_dir` (those `select` picks), read. ValueError when
    there is none with metrics."""
    experiment_dir = Path(experiment_dir)
    if not experiment_dir.is_dir():
        raise ValueError(f"{experiment_dir}: no such directory")
    dirs = run_dirs(experiment_dir)
    if not dirs:
        raise ValueError(f"{experiment_dir}: no run directories (subfolders with a {CONFIG_FILE})")
    if select is not None:
        dirs = select(dirs)
        if not dirs:
            raise ValueError(f"{experiment_dir}: no run directory of the variants and seeds asked for")
    runs, skipped = [], []
    for run_dir in dirs:
        metrics = run_dir / METRICS_FILE
        if not metrics.is_file() or not run_files.has_epochs(metrics):
            why = f"no {METRICS_FILE}" if not metrics.is_file() else f"no epochs in {METRICS_FILE} yet"
            log.warning("%s: %s; left out of the report", run_dir, why)
            skipped.append(f"{run_dir.name} ({why})")
            continue
        evaluation = run_dir / EVALUATION_FILE
        runs.append(
            Run(
                run_dir=run_dir,
                train=read_config(run_dir).get("train") or {},
                curve=read_run_curve(run_dir),
                evaluation=read_evaluation(evaluation) if evaluation.is_file() else None,
                commits=tuple(provenance.commits(starts)) if (starts := run_files.starts(run_dir)) else (),
            )
        )
    if not runs:
        raise ValueError(f"{experiment_dir}: no run directory has metrics yet ({', '.join(skipped)})")
    prefixes = {r.curve.prefix.resolve() for r in runs if r.curve.prefix is not None}
    for run in runs:
        run.is_prefix = run.run_dir.resolve() in prefixes
    return Experiment(experiment_dir, runs, skipped, select)


def last_dense_epoch(experiment: Experiment) -> int | None:
    """The epoch after which the switching runs switched: seen in their metrics (the epoch
    before the first switched one; the most common where triggers differ, and report.md's first
    line names the others), else the configs' switch_epoch; None if neither says."""
    seen = Counter(r.curve.switch_epoch - 1 for r in experiment.runs if r.curve.switch_epoch is not None)
    if seen:
        return seen.most_common(1)[0][0]
    configured = Counter(int(r.train.get("switch_epoch") or 0) for r in experiment.runs)
    configured.pop(0, None)  # 0: switch only on `d2sr switch`
    return configured.most_common(1)[0][0] if configured else None


def default_epochs(experiment: Experiment) -> list[int]:
    """The last epoch before the switch, SOON_AFTER epochs later, and the final epoch reached."""
    final = max(int(r.curve.epoch[-1]) for r in experiment.runs if not r.is_prefix)
    switch = last_dense_epoch(experiment)
    wanted = [] if switch is None else [switch, switch + SOON_AFTER]
    return sorted({e for e in wanted if 1 <= e <= final} | {final})


def success_at(run: Run, epoch: int) -> float | None:
    """Test success of the run's joined curve at `epoch`; None when it has not reached it or
    did not test then."""
    at = np.flatnonzero(run.curve.epoch == epoch)
    if not at.size:
        return None
    value = float(run.curve.test_success[at[-1]])
    return None if math.isnan(value) else value


def _mean_std(values: list[float], of: int) -> str:
    """'mean ± std' over seeds (population std, as the figure's band), noting missing seeds."""
    if not values:
        return "—"
    # One seed has no spread to show.
    text = f"{values[0]:.3f}" if len(values) == 1 else f"{np.mean(values):.3f} ± {np.std(values):.3f}"
    return text if len(values) == of else f"{text} (n={len(values)} of {of})"


def _num(value: float | None, digits: int = 3) -> str:
    return "—" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def _duration(seconds: float | None) -> str:
    if seconds is None or math.isnan(seconds):
        return "—"
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _evaluation(e: Evaluation | None) -> str:
    if e is None:
        return "—"
    text = f"{e.success_rate:.3f}"
    if e.ci95 is not None:
        text += f" [{e.ci95[0]:.3f}, {e.ci95[1]:.3f}]"
    if e.episodes is not None:
        text += f" (n={e.episodes})"
    return text


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(" --- " for _ in header) + "|",
        *("| " + " | ".join(row) + " |" for row in rows),
    ]


def _branched_from(run: Run) -> str:
    prefix = run.curve.prefix
    if prefix is None:
        return "—"
    # A sibling is named by its folder name; a prefix elsewhere by the path found.
    return prefix.name if prefix.resolve().parent == run.run_dir.resolve().parent else str(prefix)


def variant_rows(experiment: Experiment, epochs: list[int]) -> list[list[str]]:
    """Per variant label: paper name, label, seeds, success mean ± std at each epoch, evaluation mean ± std."""
    rows = []
    for label, runs in experiment.variants.items():
        seeds = [str(s) for s in sorted(r.train.get("seed", -1) for r in runs)]
        row = [display_name(label), f"`{label}`", f"{len(runs)} ({', '.join(seeds)})"]
        for epoch in epochs:
            row.append(_mean_std([v for r in runs if (v := success_at(r, epoch)) is not None], len(runs)))
        row.append(_mean_std([r.evaluation.success_rate for r in runs if r.evaluation is not None], len(runs)))
        rows.append(row)
    return rows


def switch_and_resets(curve: Curve) -> tuple[str, str]:
    """The epoch after which the run switched ('—' if it did not) and those after which it reset
    again ('—' if none), as the metrics say: the switch is the row before the first switched
    one, a reset a row whose trigger column says one fired at its end."""
    switched = "—" if curve.switch_epoch is None else str(curve.switch_epoch - 1)
    resets = [str(int(curve.epoch[i])) for i in curve.resets_after()]
    return switched, ", ".join(resets) or "—"


def run_rows(experiment: Experiment) -> list[list[str]]:
    """Per run directory: what it is, how far it got, what it cost, how well it does."""
    rows = []
    for run in experiment.runs:
        c, own = run.curve, run.own
        walls = c.wall_time_s if c.wall_time_s is not None else np.full(len(c.epoch), np.nan)
        total = float(walls[-1])
        # wall_time_s of a branch continues its prefix's, so its own share is the difference.
        own_wall = total - float(walls[c.prefix_rows - 1]) if c.prefix_rows else total
        rows.append(
            [
                f"{run.name} (prefix)" if run.is_prefix else run.name,
                str(run.train.get("method", "—")),
                str(run.train.get("dense_reward", "—")),
                str(run.train.get("seed", "—")),
                _branched_from(run),
                *switch_and_resets(c),
                f"{int(c.epoch[own][0])}–{int(c.epoch[own][-1])}",
                f"{int(c.env_steps[-1]):,}",
                _duration(own_wall),
                _duration(total),
                _num(float(c.test_success[-1])),
                _evaluation(run.evaluation),
                ", ".join(f"`{commit}`" for commit in run.commits) or "—",
            ]
        )
    return rows


def code_note(experiment: Experiment) -> list[str]:
    """A warning when the runs came from more than one commit (or some from an unknown one)."""
    recorded = {commit for run in experiment.runs for commit in run.commits}
    unknown = [run.name for run in experiment.runs if not run.commits or "unknown" in run.commits]
    if len(recorded - {"unknown"}) <= 1 and not (unknown and recorded - {"unknown"}):
        return []
    named = ", ".join(f"`{c}`" for c in sorted(recorded - {"unknown"}))
    text = f"**Mixed code:** these runs came from {len(recorded - {'unknown'})} commits ({named})"
    if unknown:
        text += f", and {len(unknown)} from a commit not recorded ({', '.join(unknown)})"
    return [text + ": differences between them may be the code's, not the methods' (see the Runs table).", ""]


REFERENCE_METHOD = "D2SR"
"""The method every other is compared against."""
THRESHOLDS = (0.5, 0.9)


def _ci(interval: tuple[float, float]) -> str:
    return f"[{_num(interval[0])}, {_num(interval[1])}]"


def _p(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.4f}"


def evaluated_scores(experiment: Experiment) -> dict[str, list[tuple[int, float]]]:
    """(seed, evaluate success) of every evaluated run, by method name, in seed order."""
    scores: dict[str, list[tuple[int, float]]] = {}
    for label, runs in experiment.variants.items():
        found = sorted((int(r.train.get("seed", -1)), r.evaluation.success_rate) for r in runs if r.evaluation)
        if found:
            scores[display_name(label)] = found
    return scores


PAPER_METHODS = frozenset(m.paper_name for m in METHODS.values())
"""The paper's method names; any other label's name (D2SR-warmup, D2SR-plateau) is a variant beyond it."""
BEYOND_THE_PAPER_AGAINST = (REFERENCE_METHOD, "Sparse")
"""What a variant beyond the paper's methods (a label of no method, e.g. d2sr-warmup) is tested
against: the question is whether it improves on D2SR, and on the baseline D2SR must beat."""


def comparisons(names: list[str]) -> list[tuple[str, str]]:
    """(x, y) pairs to test, H1: x is better. D2SR against each other method of the paper; each
    variant beyond the paper against D2SR and Sparse, where they are there."""
    pairs = [(REFERENCE_METHOD, name) for name in names if name in PAPER_METHODS and name != REFERENCE_METHOD]
    for name in names:
        if name not in PAPER_METHODS:
            pairs += [(name, other) for other in BEYOND_THE_PAPER_AGAINST if other in names]
    return pairs


def comparison_section(experiment: Experiment) -> list[str]:
    """Statistics over seeds of the evaluated runs (d2sr.cli.comparison): [] unless D2SR and at
    least one other method have evaluations."""
    from d2sr.cli.comparison import BOOTSTRAP_REPS, first_reaching, method_scores, versus

    scores = evaluated_scores(experiment)
    if REFERENCE_METHOD not in scores or len(scores) < 2:
        return []
    values = {name: [v for _, v in found] for name, found in scores.items()}
    methods = method_scores(values)
    method_rows = [
        [
            m.name,
            str(len(m.scores)),
            ", ".join(f"s{seed}: {v:.2f}" for seed, v in scores[m.name]),
            f"{m.mean:.3f} {_ci(m.mean_ci)}",
            f"{m.iqm:.3f} {_ci(m.iqm_ci)}",
        ]
        for m in methods
    ]
    versus_rows = []
    for x, y in comparisons(list(values)):
        v = versus(x, values[x], y, values[y])
        versus_rows.append(
            [
                f"{x} vs {y}",
                f"{v.probability_of_improvement:.3f} {_ci(v.poi_ci)}",
                f"{v.mean_difference:+.3f} {_ci(v.difference_ci)}",
                _p(v.welch_p),
                _p(v.permutation_p),
            ]
        )
    seed_rows = []
    for run in experiment.runs:
        if run.is_prefix:
            continue
        c = run.curve
        cells = []
        for threshold in THRESHOLDS:
            at = first_reaching(c.env_steps, c.test_success, threshold)
            cells.append(f"{at:,.0f}" if at is not None else f"not by {int(c.env_steps[-1]):,}")
        seed_rows.append([run.name, display_name(run.label), str(run.train.get("seed", "—")), *cells])
    return [
        "## Comparison over seeds",
        "",
        "One score per run, its `d2sr evaluate` success rate: the seeds are the samples, so these intervals "
        "cover the seed-to-seed variance (the per-run Wilson intervals below cover only the episodes). Mean and "
        f"interquartile mean (IQM) with 95 % stratified bootstrap intervals ({BOOTSTRAP_REPS:,} resamples, "
        "rliable).",
        "",
        *_table(["method", "seeds", "per seed", "mean [95 % CI]", "IQM [95 % CI]"], method_rows),
        "",
        f"{REFERENCE_METHOD} against each other method of the paper, and each variant beyond it against "
        f"{' and '.join(BEYOND_THE_PAPER_AGAINST)}: the probability that a seed of the first scores above a seed "
        "of the second (ties half; bootstrap interval, rliable), the difference in means with its 95 % Welch "
        "interval, a one-sided Welch t-test and an exact one-sided permutation test of the difference (every split "
        "of the pooled seeds; scipy.stats). H1: the first is better. Runs of one seed share its streams (and a "
        "branch its prefix), so these tests, which take the two groups as independent, are conservative there.",
        "",
        *_table(
            ["comparison", "P(improvement) [95 % CI]", "difference in means [95 % CI]", "Welch p", "permutation p"],
            versus_rows,
        ),
        "",
        "Env steps at which the 5-epoch moving mean of the learner's test success first reaches 0.5 and 0.9.",
        "",
        *_table(["run directory", "method", "seed", "reaches 0.5 at", "reaches 0.9 at"], seed_rows),
        "",
    ]


RECOVERY_THRESHOLD = 0.5
"""The test success whose 5-epoch moving mean marks a run as recovered after the switch."""


@dataclass(frozen=True)
class Recovery:
    """How long after its switch a run's 5-epoch mean test success first reached RECOVERY_THRESHOLD."""

    after_epoch: int
    """The run's own switch (the epoch after which it switched), or, for a run that never
    switched, the experiment's: the same clock for every method."""
    switched: bool
    epochs: int | None
    """Epochs after `after_epoch` until then; None if it has not."""
    env_steps: float | None
    updates: float | None
    """Learner updates after `after_epoch` until then, warm-ups included (None if not recorded)."""
    warmup_updates: float | None
    """Warm-up updates the run did in all (None if not recorded)."""
    env_steps_total: float | None
    """Env steps from the run's start until then (a branch's include its prefix's): what a run
    that switched earlier or later than another spent in all."""
    updates_total: float | None
    """Learner updates from the run's start until then, warm-ups included (None if not recorded)."""
    epochs_left: int
    """Epochs after `after_epoch` the run has."""


def recovery(run: Run, experiment_switch: int | None) -> Recovery | None:
    """A run's Recovery; None when neither it nor the experiment switched, or the run ends before."""
    c = run.curve
    after = c.switch_epoch - 1 if c.switch_epoch is not None else experiment_switch
    if after is None or not (c.epoch == after).any() or int(c.epoch[-1]) <= after:
        return None
    from d2sr.cli.comparison import first_reaching_row

    base = int(np.flatnonzero(c.epoch == after)[-1])
    # Windows of epochs after the switch only: dense epochs above the threshold must not make a
    # run that collapsed at the switch look recovered.
    reached = first_reaching_row(c.test_success[base + 1 :], RECOVERY_THRESHOLD)
    row = None if reached is None else base + 1 + reached
    updates = updates_total = None
    if row is not None and c.updates is not None and np.isfinite(c.updates[[base, row]]).all():
        updates, updates_total = float(c.updates[row] - c.updates[base]), float(c.updates[row])
    warmups = c.warmup_updates[np.isfinite(c.warmup_updates)] if c.warmup_updates is not None else np.array([])
    return Recovery(
        after_epoch=after,
        switched=c.switch_epoch is not None,
        epochs=None if row is None else int(c.epoch[row]) - after,
        env_steps=None if row is None else float(c.env_steps[row] - c.env_steps[base]),
        updates=updates,
        warmup_updates=float(warmups[-1]) if len(warmups) else None,
        env_steps_total=None if row is None else float(c.env_steps[row]),
        updates_total=updates_total,
        epochs_left=int(c.epoch[-1]) - after,
    )


def _count(value: float | None) -> str:
    return "—" if value is None else f"{value:,.0f}"


def against_reference_rows(recoveries: dict[str, dict[int, Recovery]]) -> list[list[str]]:
    """Each variant beyond the paper against D2SR, seed by seed: per measure (env steps, updates,
    both from the run's start until it recovered), the pairs' differences (variant - D2SR), their
    mean and an exact one-sided sign-flip p (H1: the variant needs fewer). A seed where either run
    did not recover, or did not record its updates, is shown but left out of the mean and the test."""
    from d2sr.cli.comparison import paired_permutation_p

    reference = recoveries.get(REFERENCE_METHOD)
    if not reference:
        return []
    rows = []
    for name, runs in recoveries.items():
        if name in PAPER_METHODS:
            continue
        seeds = sorted(set(runs) & set(reference))
        for measure, field in (("env steps", "env_steps_total"), ("updates", "updates_total")):
            cells, ours, theirs = [], [], []
            for seed in seeds:
                pair = ((name, runs[seed]), (REFERENCE_METHOD, reference[seed]))
                mine, ref = (getattr(r, field) for _, r in pair)
                if mine is None or ref is None:
                    why = [
                        f"{n} not {'recovered' if r.epochs is None else 'recorded'}"
                        for n, r in pair
                        if getattr(r, field) is None
                    ]
                    cells.append(f"s{seed}: — ({', '.join(why)})")
                    continue
                ours.append(mine)
                theirs.append(ref)
                cells.append(f"s{seed}: {mine - ref:+,.0f}")
            difference = f"{np.mean(ours) - np.mean(theirs):+,.0f}" if ours else "—"
            p = paired_permutation_p(ours, theirs)
            rows.append(
                [
                    f"{name} vs {REFERENCE_METHOD}",
                    measure,
                    f"{len(ours)} of {len(seeds)}",
                    "; ".join(cells) or "—",
                    difference,
                    _p(p),
                ]
            )
    return rows


def after_switch_section(experiment: Experiment) -> list[str]:
    """Per run, how long after the switch it recovered; per method, the seeds' recoveries and
    the width of its band after the switch; each variant beyond the paper against D2SR, seed by
    seed. [] when no run has a switch to count from."""
    from d2sr.cli.comparison import band_width

    switch = last_dense_epoch(experiment)
    run_rows, method_rows = [], []
    recoveries: dict[str, dict[int, Recovery]] = {}
    for label, runs in experiment.variants.items():
        found = [(run, r) for run in runs if (r := recovery(run, switch)) is not None]
        recoveries[display_name(label)] = {int(run.train["seed"]): r for run, r in found if "seed" in run.train}
        for run, r in found:
            run_rows.append(
                [
                    run.name,
                    display_name(label),
                    str(run.train.get("seed", "—")),
                    str(r.after_epoch) if r.switched else f"— (counted from {r.after_epoch})",
                    _count(r.warmup_updates) if r.switched else "—",  # no switch, no reset to warm up after
                    str(r.epochs) if r.epochs is not None else f"not in {r.epochs_left}",
                    _count(r.env_steps),
                    _count(r.updates),
                    f"{run.evaluation.success_rate:.2f}" if run.evaluation else "—",
                ]
            )
        if not found or switch is None:
            continue
        reached = [r.epochs for _, r in found if r.epochs is not None]
        band = band_width([(run.curve.epoch, run.curve.test_success) for run in runs], switch)
        method_rows.append(
            [
                display_name(label),
                str(len(runs)),
                f"{len(reached)} of {len(found)}",
                ", ".join(str(e) for e in sorted(reached)) or "—",
                "—" if math.isnan(band.width) else f"{band.width:.3f} (epochs {band.first}–{band.last})",
            ]
        )
    if not run_rows:
        return []
    lines = [
        "## After the switch",
        "",
        f"How long after the switch each run's 5-epoch moving mean of test success first reached "
        f"{RECOVERY_THRESHOLD} (windows of epochs after the switch only, so 5 epochs at the least): in epochs, "
        "env steps (interactions) and learner updates (compute, warm-ups included). A run that never switched "
        "counts from the experiment's switch, the same clock as the others.",
        "",
        *_table(
            [
                "run directory",
                "method",
                "seed",
                "switched after",
                "warm-up updates",
                f"epochs to {RECOVERY_THRESHOLD}",
                "env steps",
                "updates",
                "evaluate success",
            ],
            run_rows,
        ),
        "",
    ]
    if method_rows:
        lines += [
            f"Per method: the seeds that recovered, their epochs after the switch, and the band after epoch "
            f"{switch}: the std over seeds of test success at each later epoch that every seed has reached "
            "(the figure's shaded band, the paper's shadow area), averaged over those epochs (— with one seed).",
            "",
            *_table(["method", "seeds", "recovered", "epochs to recover", "band after the switch"], method_rows),
            "",
        ]
    if versus_rows := against_reference_rows(recoveries):
        lines += [
            f"Each variant beyond the paper against {REFERENCE_METHOD}, seed by seed: the env steps and updates from "
            f"each run's start until its 5-epoch mean first reached {RECOVERY_THRESHOLD} after the switch (a branch's "
            "count includes its prefix's, so a run that switched earlier or later pays for its whole dense phase), "
            "the variant's minus D2SR's of the same seed, their mean, and an exact one-sided sign-flip test over the "
            "pairs (every flip; scipy.stats). H1: the variant needs fewer. A seed's two runs share its streams, so "
            "pairing them takes out what the seed alone decides; with n pairs the smallest p is 1/2^n (0.125 for "
            "three).",
            "",
            *_table(
                [
                    "comparison",
                    "measure",
                    "seeds paired",
                    "per seed (variant - D2SR)",
                    "mean difference",
                    "sign-flip p",
                ],
                versus_rows,
            ),
            "",
        ]
    return lines


def caption(experiment: Experiment, x: XAxis, seed_lines: bool) -> str:
    """What the figure shows, with the update rate the runs trained at (from their configs)."""
    rates = set()
    for run in experiment.runs:
        tables = read_config(run.run_dir)
        batch = (tables.get("learner") or {}).get("batch_size")
        rates.add((run.train.get("updates_per_episode"), batch))
    rate = "; ".join(f"{u:g} updates of batch {b} per episode" for u, b in sorted(rates, key=str) if u and b)
    seeds = "; thin lines: each seed" if seed_lines else ""
    return f"Test success, mean ± std over seeds{seeds}, against {X_LABELS[x]}" + (f"; {rate}." if rate else ".")


def render(
    experiment: Experiment, epochs: list[int], figure: Path, x: XAxis = "epoch", seed_lines: bool = False
) -> str:
    """report.md's text."""
    runs = experiment.runs
    envs = sorted({str(r.train.get("env", "?")) for r in runs})
    n_prefix = sum(r.is_prefix for r in runs)
    switch = last_dense_epoch(experiment)
    others = sorted({r.curve.switch_epoch - 1 for r in runs if r.curve.switch_epoch is not None} - {switch})
    also = f" (most runs; also {', '.join(map(str, others))}, see Runs)" if others else ""
    lines = [
        f"# {experiment.experiment_dir.name}",
        "",
        f"Env {', '.join(envs)}; switch after epoch {switch if switch is not None else '— (none)'}{also}; "
        f"{len(runs)} run directories ({n_prefix} prefix)"
        + (f"; selected: {experiment.select.describe()}" if experiment.select else "")
        + ". Generated by `d2sr report` from each run's "
        f"{CONFIG_FILE}, {METRICS_FILE} and {EVALUATION_FILE}.",
        "",
        *code_note(experiment),
        f"![{experiment.experiment_dir.name}]({figure.name})",
        "",
        caption(experiment, x, seed_lines),
        "",
        *comparison_section(experiment),
        *after_switch_section(experiment),
        "## Test success by variant",
        "",
        "The learner's test success (mean ± std over seeds; population std, as the figure's band) at "
        "fixed epochs, a branch's epochs before its own coming from its prefix run; then the independent "
        f"`d2sr evaluate` success rate ({EVALUATION_FILE}), mean ± std over the seeds that have one.",
        "",
        *_table(
            ["variant", "label", "seeds", *(f"success @ epoch {e}" for e in epochs), "evaluate success"],
            variant_rows(experiment, epochs),
        ),
        "",
        "## Runs",
        "",
        "Switched after and reset again after are epochs (a reset after the switch is a plateau of the "
        "sparse phase). Epochs are the run's own rows; env steps and wall time with prefix are cumulative from epoch 1 "
        "(a branch continues its prefix's); final success is the last epoch's test; evaluate is "
        "success [95 % CI] (episodes); commit is the code of each start (`+dirty`: with uncommitted changes).",
        "",
        *_table(
            [
                "run",
                "method",
                "dense reward",
                "seed",
                "branched from",
                "switched after",
                "reset again after",
                "epochs",
                "env steps",
                "wall time (own)",
                "wall time (with prefix)",
                "final test success",
                "evaluate success",
                "commit",
            ],
            run_rows(experiment),
        ),
    ]
    if experiment.skipped:
        lines += ["", f"Left out: {', '.join(experiment.skipped)}."]
    return "\n".join(lines) + "\n"


def report(
    experiment_dir: Path,
    epochs: list[int] | None = None,
    x: XAxis = "epoch",
    *,
    seed_lines: bool = False,
    reference: Reference | None = None,
    out_dir: Path | None = None,
    select: Selection | None = None,
) -> str:
    """Regenerate <DIR name>.png and report.md in `out_dir` (default: DIR itself), of the runs
    `select` picks (default: all); returns the markdown. ValueError on unreadable inputs (see
    collect)."""
    experiment = collect(experiment_dir, select)
    epochs = sorted(set(epochs)) if epochs else default_epochs(experiment)
    out_dir = Path(out_dir) if out_dir is not None else Path(experiment_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figure = out_dir / f"{Path(experiment_dir).resolve().name}.png"
    envs = sorted({str(r.train.get("env", "?")) for r in experiment.runs})
    title = f"{figure.stem} on {', '.join(envs)}"
    plot_runs(
        [r.run_dir for r in experiment.runs], figure, title=title, x=x, seed_lines=seed_lines, reference=reference
    )
    text = render(experiment, epochs, figure, x, seed_lines)
    out = out_dir / REPORT_FILE
    atomic_file.write_text(out, text)  # a reader finds the old report or the new one, like the figure
    return text


@dataclass
class ReportConfig:
    """Summarise an experiment folder: the paper-style figure and report.md (test success per
    variant at fixed epochs, and one row per run), every number read from the run directories.

    Default epochs: the last before the switch, 5 after it, and the final one. A subfolder
    without metrics.csv is left out with a warning; a branch whose prefix is missing is an error.

    Examples:
      d2sr report runs/baselines
      d2sr report docs/results/baselines --epochs 20,25,60
      d2sr report runs/ablation --x env_steps
      d2sr report docs/results/push-120 --variants d2sr sparse d2sr-warmup --seeds 1-3 --out adaptive
    """

    experiment_dir: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="EXPERIMENT_DIR")]
    """Experiment folder: one run directory per (variant, seed), prefix runs beside their branches."""
    epochs: str = ""
    """Comma-separated epochs for the variant table, e.g. 20,25,60 (default: before, soon after the switch, final)."""
    x: XAxis = "epoch"
    """x axis of the figure: epoch, env_steps or updates (the learner's, warm-ups included)."""
    seed_lines: bool = False
    """Draw each seed's curve too, thin, beside its method's mean ± std."""
    reference: str = ""
    """A published result to mark, X:SUCCESS:TEXT (X in the figure's x units), e.g. '540000:0.9:DRLib Sparse'."""
    out: Path | None = None
    """Folder for the figure and report.md (default: the experiment folder), so that a regenerated report need not rewrite tracked files."""
    variants: tuple[str, ...] = ()
    """Only these variant labels, as the run directories are named (e.g. d2sr sparse d2sr-warmup); their prefixes come along (default: all)."""
    seeds: str = ""
    """Only these seeds: comma-separated, ranges allowed, e.g. 1-3 or 0,2 (default: all)."""
    finished: bool = False
    """Only the runs that trained all their epochs (an experiment still running: no half-trained run shown)."""

    def validate(self) -> None:
        if self.reference:
            try:
                Reference.parse(self.reference)
            except ValueError as err:
                raise ConfigError(str(err)) from None
        d = Path(self.experiment_dir)
        if not d.is_dir():
            raise ConfigError(f"{d}: no such directory")
        dirs = run_dirs(d)
        if not dirs:
            raise ConfigError(f"{d}: no run directories (subfolders with a {CONFIG_FILE})")
        self.epoch_list()
        labels = sorted({run_label(r) for r in dirs})
        unknown = [v for v in self.variants if v not in labels]
        if unknown:
            raise ConfigError(f"--variants {' '.join(unknown)}: {d} has {', '.join(labels)}")
        seeds = self.seed_set()
        if seeds is not None and not seeds & {run_seed(r) for r in dirs}:
            raise ConfigError(f"--seeds {self.seeds}: no run directory of {d} has one of them")

    def seed_set(self) -> frozenset[int] | None:
        """--seeds as numbers (None: all); ConfigError if it is not whole numbers and ranges."""
        text = self.seeds.replace(" ", "")
        if not text:
            return None
        seeds: set[int] = set()
        try:
            for part in filter(None, text.split(",")):
                low, _, high = part.partition("-")
                seeds.update(range(int(low), int(high or low) + 1))
        except ValueError:
            raise ConfigError(f"--seeds takes whole numbers and ranges, e.g. 1-3 or 0,2, got {self.seeds!r}") from None
        if not seeds:
            raise ConfigError(f"--seeds names no seed: {self.seeds!r}")
        return frozenset(seeds)

    def selection(self) -> Selection | None:
        labels, seeds = frozenset(self.variants) or None, self.seed_set()
        if labels is None and seeds is None and not self.finished:
            return None
        return Selection(labels, seeds, self.finished)

    def epoch_list(self) -> list[int] | None:
        """--epochs as numbers; ConfigError if one is not a positive integer."""
        if not self.epochs.strip():
            return None
        try:
            epochs = [int(e) for e in self.epochs.replace(" ", "").split(",") if e]
        except ValueError:
            raise ConfigError(f"--epochs takes comma-separated whole numbers, got {self.epochs!r}") from None
        if not epochs or min(epochs) < 1:
            raise ConfigError(f"--epochs must be >= 1, got {self.epochs!r}")
        return epochs


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(ReportConfig, argv, prog="d2sr report")
    setup_logging("warning", "d2sr")
    try:
        reference = Reference.parse(cfg.reference) if cfg.reference else None
        text = report(
            cfg.experiment_dir,
            cfg.epoch_list(),
            cfg.x,
            seed_lines=cfg.seed_lines,
            reference=reference,
            out_dir=cfg.out,
            select=cfg.selection(),
        )
    except (OSError, ValueError) as err:
        print(f"d2sr report: error: {err}", file=sys.stderr)
        sys.exit(1)
    sys.stdout.write(text)
    name, out = Path(cfg.experiment_dir).resolve().name, cfg.out or Path(cfg.experiment_dir)
    print(f"wrote {out / f'{name}.png'} and {out / REPORT_FILE}", file=sys.stderr)
