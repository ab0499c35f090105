"""report.md: an experiment folder's figure and tables, every number read from its run
directories (config.yaml, metrics.csv, evaluation.json), none typed in.

`report` writes DIR/<DIR name>.png (as `d2sr plot`) and DIR/report.md and returns the markdown,
which `d2sr report` prints. A run directory is a subfolder with a config.yaml; one without
metrics (yet) is skipped with a warning, so a report of a half-finished experiment still covers
what has finished. A branch whose prefix run is missing, or a file that cannot be read, is a
ValueError (`d2sr report` exits 1).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from d2sr.analysis.labels import display_name
from d2sr.analysis.measures import (
    BEYOND_THE_PAPER_AGAINST,
    PAPER_METHODS,
    RECOVERY_THRESHOLD,
    REFERENCE_METHOD,
    THRESHOLDS,
    Recovery,
    comparisons,
    default_epochs,
    evaluated_scores,
    last_dense_epoch,
    recovery,
    success_at,
)
from d2sr.analysis.plots import X_LABELS, Reference, XAxis, plot_runs
from d2sr.analysis.results import Evaluation, ExperimentResults, Run, Selection, collect
from d2sr.core import atomic_file
from d2sr.core.run_dir import CONFIG_FILE, EVALUATION_FILE, METRICS_FILE, Curve, read_config

REPORT_FILE = "report.md"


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


def variant_rows(experiment: ExperimentResults, epochs: list[int]) -> list[list[str]]:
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


def run_rows(experiment: ExperimentResults) -> list[list[str]]:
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


def code_note(experiment: ExperimentResults) -> list[str]:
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


def _ci(interval: tuple[float, float]) -> str:
    return f"[{_num(interval[0])}, {_num(interval[1])}]"


def _p(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.4f}"


def comparison_section(experiment: ExperimentResults) -> list[str]:
    """Statistics over seeds of the evaluated runs (d2sr.analysis.comparison): [] unless D2SR and at
    least one other method have evaluations."""
    from d2sr.analysis.comparison import BOOTSTRAP_REPS, first_reaching, method_scores, versus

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


def _count(value: float | None) -> str:
    return "—" if value is None else f"{value:,.0f}"


def against_reference_rows(recoveries: dict[str, dict[int, Recovery]]) -> list[list[str]]:
    """Each variant beyond the paper against D2SR, seed by seed: per measure (env steps, updates,
    both from the run's start until it recovered), the pairs' differences (variant - D2SR), their
    mean and an exact one-sided sign-flip p (H1: the variant needs fewer). A seed where either run
    did not recover, or did not record its updates, is shown but left out of the mean and the test."""
    from d2sr.analysis.comparison import paired_permutation_p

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


def after_switch_section(experiment: ExperimentResults) -> list[str]:
    """Per run, how long after the switch it recovered; per method, the seeds' recoveries and
    the width of its band after the switch; each variant beyond the paper against D2SR, seed by
    seed. [] when no run has a switch to count from."""
    from d2sr.analysis.comparison import band_width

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


def caption(experiment: ExperimentResults, x: XAxis, seed_lines: bool) -> str:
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
    experiment: ExperimentResults, epochs: list[int], figure: Path, x: XAxis = "epoch", seed_lines: bool = False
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
