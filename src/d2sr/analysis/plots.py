"""Learning curves: one run's curve.png, and the paper-style mean ± std over seeds per variant.

A run may be a branch: its config.yaml's `train.branch_from` names the prefix run that trained
the dense phase up to the switch, and its metrics.csv starts after it. `run_dir.read_run_curve` joins
the two, so every figure and table sees a branch's whole curve from epoch 1.
"""

from __future__ import annotations

import logging
import warnings
from collections import defaultdict
from dataclasses import dataclass
from functools import reduce
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from d2sr.analysis.labels import display_name, group_order, run_label
from d2sr.core import atomic_file
from d2sr.core.methods import METHODS
from d2sr.core.run_dir import Curve, branch_source, read_config, read_curve, read_run_curve

if TYPE_CHECKING:
    from matplotlib.figure import Figure


log = logging.getLogger("d2sr.plot")


XAxis = Literal["epoch", "env_steps", "updates"]


X_LABELS = {"epoch": "epoch", "env_steps": "env steps", "updates": "learner updates"}


def x_values(curve: Curve, x: XAxis) -> np.ndarray:
    """A curve's x coordinates: its epochs, env steps or updates (a warm-up's compute shows on
    the last, not on the others)."""
    if x == "epoch":
        return curve.epoch
    if x == "updates":
        return curve.updates if curve.updates is not None else np.full(len(curve.epoch), np.nan)
    return curve.env_steps


LabelBy = Literal["label", "method", "dense_reward", "noise"]


def _save(fig: Figure, out: Path) -> None:
    """Write the figure atomically, so a reader (or a crash mid-write) never sees half a PNG."""
    with atomic_file.replacing(Path(out)) as tmp:
        fig.savefig(tmp, format="png")


def _switch_at(curve: Curve, x: XAxis) -> float | None:
    """Where the switch goes on the x axis: it happens at the start of its epoch, that is
    right after the previous row (the last dense epoch's point)."""
    if curve.switch_epoch is None:
        return None
    if x == "epoch":
        return float(curve.switch_epoch - 1)
    first = int(np.argmax(curve.epoch == curve.switch_epoch))
    return float(x_values(curve, x)[first - 1]) if first > 0 else 0.0


def _figure(width: float, height: float, quality: bool) -> tuple[Figure, Any, Any]:
    """The success axes, and below them, sharing x, the sample-quality axes when there are
    indicators to draw (None otherwise: runs recorded before them keep their one panel).
    A bare Figure renders to files with Agg, without pyplot: nothing global to close, and
    commands that only plan or read runs skip pyplot's import (about 1.3 s of CPU)."""
    from matplotlib.figure import Figure

    if not quality:
        fig = Figure(figsize=(width, height), dpi=110)
        return fig, fig.subplots(), None
    fig = Figure(figsize=(width, height * 1.45), dpi=110)
    ax, qax = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": (2, 1)})
    return fig, ax, qax


def _finish_quality(qax: Any, xlabel: str, *, moved: bool) -> None:
    qax.plot([], [], color="black", linewidth=1.2, label="reached the goal")
    if moved:  # FetchReach has no object: no line, no legend entry
        qax.plot([], [], color="black", linewidth=1.2, linestyle="--", label="moved the object")
    qax.set(xlabel=xlabel, ylabel="episodes so far")
    qax.grid(alpha=0.3)
    qax.legend(loc="upper left", fontsize=7)


def _draw_curve(curve: Curve, out: Path, title: str) -> None:
    fig, ax, qax = _figure(6, 3.6, curve.has_quality)
    n = curve.prefix_rows
    if n:
        # The shared dense phase, lighter and dashed; the run's own line starts at its last
        # point so the two read as one curve.
        ax.plot(
            curve.env_steps[:n],
            curve.test_success[:n],
            color="tab:blue",
            alpha=0.45,
            linestyle="--",
            marker="o",
            markersize=2,
            linewidth=1.2,
            label=f"prefix {curve.prefix.name if curve.prefix else ''}",
        )
    start = max(n - 1, 0)
    ax.plot(
        curve.env_steps[start:],
        curve.test_success[start:],
        color="tab:blue",
        marker="o",
        markersize=2,
        linewidth=1.2,
        label="this run" if n else None,
    )
    at = _switch_at(curve, "env_steps")
    if at is not None:
        ax.axvline(
            at, color="tab:red", linestyle="--", linewidth=1, label=f"switch (before epoch {curve.switch_epoch})"
        )
    for k, i in enumerate(curve.resets_after()):
        ax.axvline(
            curve.env_steps[i],
            color="tab:green",
            linestyle=":",
            linewidth=1.2,
            label="reset again (plateau)" if k == 0 else None,
        )
    if n or at is not None:
        ax.legend(loc="lower right", fontsize=8)
    ax.set(xlabel="env steps" if qax is None else "", ylabel="test success rate", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    if qax is not None and curve.reached is not None and curve.moved is not None:
        # The replay's sample-quality indicators: what the buffer holds for the sparse reward.
        qax.plot(curve.env_steps, curve.reached, color="tab:purple", linewidth=1.2)
        qax.plot(curve.env_steps, curve.moved, color="tab:purple", linewidth=1.2, linestyle="--")
        if at is not None:
            qax.axvline(at, color="tab:red", linestyle="--", linewidth=1)
        _finish_quality(qax, "env steps", moved=bool(np.isfinite(curve.moved).any()))
    fig.tight_layout()
    _save(fig, out)


def plot_curve(metrics_csv: Path, out: Path, title: str = "") -> None:
    """Test success vs env steps of one metrics.csv, the switch marked; written atomically."""
    _draw_curve(read_curve(metrics_csv), out, title)


def plot_run(run_dir: Path, out: Path, title: str = "") -> None:
    """Test success vs env steps of one run joined to its prefix (drawn lighter and dashed),
    the switch marked; written atomically to `out`."""
    _draw_curve(read_run_curve(run_dir), out, title)


def prefix_runs(run_dirs: list[Path]) -> set[Path]:
    """The resolved run directories among `run_dirs` that another of them branches from."""
    given = {Path(d).resolve() for d in run_dirs}
    sources = set()
    for run_dir in run_dirs:
        source = branch_source(Path(run_dir))
        if source is not None:
            sources.add(source.resolve())
    return given & sources


def _group_label(run_dir: Path, label_by: LabelBy) -> str:
    if label_by == "label":
        return display_name(run_label(run_dir))
    config = read_config(run_dir).get("train") or {}
    name = METHODS[config["method"]].paper_name
    if label_by == "method":
        return name
    if label_by == "dense_reward":
        return f"{name} {config['dense_reward']}"
    return f"{name}{' + noise' if config['noise'] > 0 else ''}"


@dataclass(frozen=True)
class Reference:
    """A published result to read a figure against: a point (x, success) and what it is."""

    x: float
    success: float
    text: str

    @classmethod
    def parse(cls, spec: str) -> Reference:
        """`X:SUCCESS:TEXT`, e.g. `540000:0.9:DRLib Sparse`; ValueError naming the problem."""
        parts = spec.split(":", 2)
        try:
            x, success, text = float(parts[0]), float(parts[1]), parts[2].strip()
        except (ValueError, IndexError):
            raise ValueError(f"a reference is X:SUCCESS:TEXT, e.g. 540000:0.9:DRLib Sparse, got {spec!r}") from None
        if not text or not 0.0 <= success <= 1.0 or x < 0:
            raise ValueError(f"a reference needs X >= 0, SUCCESS in [0, 1] and a text, got {spec!r}")
        return cls(x, success, text)


def _draw_reference(ax: Any, ref: Reference) -> None:
    """The point where it lies inside the axes; else an arrow at the right edge pointing past it."""
    left, right = ax.get_xlim()
    if ref.x <= right:
        ax.plot(ref.x, ref.success, "*", color="black", markersize=10, label=ref.text)
        return
    ax.annotate(
        f"{ref.text}\n(at {ref.x:,.0f}) →",
        xy=(right, ref.success),
        xytext=(right - 0.02 * (right - left), ref.success),
        ha="right",
        va="center",
        fontsize=7,
        arrowprops={"arrowstyle": "-|>", "color": "black"},
    )


def plot_runs(
    run_dirs: list[Path],
    out: Path,
    title: str = "",
    label_by: LabelBy = "label",
    x: XAxis = "epoch",
    *,
    seed_lines: bool = False,
    reference: Reference | None = None,
) -> dict[str, int]:
    """Mean ± std (over seeds) of test success per group vs epoch or env steps, as the paper's
    figures, the switch marked; written atomically. Branches are joined to their prefix, and
    prefix runs (those another given run branches from) are not drawn on their own. Groups are
    the run-directory label (`<label>-s<seed>`, method names shown as the paper's), or the
    config's method / dense reward / noise. `seed_lines`: each seed's own curve too, thin;
    `reference`: a published result marked (at the right edge when it lies beyond the runs).
    Returns the number of distinct seeds per group (fewer than its runs where a group holds
    several variants of one seed, e.g. --label-by method over an experiment of dense rewards)."""
    if label_by not in ("label", "method", "dense_reward", "noise"):
        raise ValueError(f"label_by must be label, method, dense_reward or noise, got {label_by!r}")
    if x not in X_LABELS:
        raise ValueError(f"x must be one of {', '.join(X_LABELS)}, got {x!r}")
    prefixes = prefix_runs(run_dirs)
    groups: dict[str, list[Curve]] = defaultdict(list)
    seeds: dict[str, set[object]] = defaultdict(set)
    for run_dir in run_dirs:
        if Path(run_dir).resolve() not in prefixes:
            label = _group_label(Path(run_dir), label_by)
            groups[label].append(read_run_curve(Path(run_dir)))
            seeds[label].add((read_config(Path(run_dir)).get("train") or {}).get("seed", Path(run_dir).name))
    fig, ax, qax = _figure(7, 4.2, any(c.has_quality for curves in groups.values() for c in curves))
    switches: set[float] = set()
    used: set[str] = set()
    for label, curves in sorted(groups.items(), key=lambda item: group_order(item[0])):
        # Seeds are aligned on the epochs they all have (a run still going is shorter).
        epochs = reduce(np.intersect1d, [c.epoch for c in curves])
        index = [{int(e): i for i, e in enumerate(c.epoch)} for c in curves]
        rows = [[at[int(e)] for e in epochs] for at in index]
        success = np.stack([c.test_success[r] for c, r in zip(curves, rows, strict=True)])
        xs = epochs if x == "epoch" else np.mean([x_values(c, x)[r] for c, r in zip(curves, rows, strict=True)], axis=0)
        with warnings.catch_warnings():  # an epoch no seed tested is NaN, not a warning
            warnings.simplefilter("ignore", RuntimeWarning)
            mean, std = np.nanmean(success, axis=0), np.nanstd(success, axis=0)
        # Branches share their prefix's dense phase: drawn dashed and lighter up to the branch
        # point, so lines lying on one another there read as shared, not as a coincidence.
        shared = (
            int(np.sum(epochs < min(c.epoch[c.prefix_rows] for c in curves)))
            if all(c.prefix_rows for c in curves)
            else 0
        )
        (line,) = ax.plot(
            xs[max(shared - 1, 0) :],
            mean[max(shared - 1, 0) :],
            label=f"{label} ({_sample(len(curves), len(seeds[label]))})",
            linewidth=1.4,
        )
        if shared:
            ax.plot(xs[:shared], mean[:shared], color=line.get_color(), linestyle="--", alpha=0.5, linewidth=1.2)
        ax.fill_between(xs, mean - std, mean + std, alpha=0.2)
        if qax is not None:
            with warnings.catch_warnings():  # a group without indicators (older runs) draws nothing
                warnings.simplefilter("ignore", RuntimeWarning)
                for values, style in ((lambda c: c.reached, "-"), (lambda c: c.moved, "--")):
                    columns = [values(c) for c in curves]
                    if all(v is not None for v in columns):
                        stacked = np.stack([v[r] for v, r in zip(columns, rows, strict=True)])  # type: ignore[index]
                        qax.plot(
                            xs, np.nanmean(stacked, axis=0), color=line.get_color(), linestyle=style, linewidth=1.2
                        )
        if seed_lines:
            for c in curves:
                ax.plot(x_values(c, x), c.test_success, color=line.get_color(),
                        linewidth=0.5, alpha=0.45)  # fmt: skip
        switches |= {at for c in curves if (at := _switch_at(c, x)) is not None}
        # Each seed's own switch and later resets, on its group's mean line: a plateau trigger
        # switches each seed at a different epoch, so a grey line alone cannot say whose it is.
        point = {int(e): i for i, e in enumerate(epochs)}
        for c in curves:
            events = [("v", c.switch_epoch - 1)] if c.switch_epoch is not None else []
            events += [("^", int(c.epoch[i])) for i in c.resets_after()]
            for marker, epoch in events:
                if epoch in point:
                    ax.plot(
                        xs[point[epoch]],
                        mean[point[epoch]],
                        marker,
                        color=line.get_color(),
                        markeredgecolor="black",
                        markersize=6,
                    )
                    used.add(marker)
    for i, at in enumerate(sorted(switches)):
        ax.axvline(at, color="grey", linestyle="--", linewidth=0.8, label="switch" if i == 0 else None)
    for marker, text in (("v", "a seed's switch"), ("^", "a seed's reset again (plateau)")):
        if marker in used:
            ax.plot([], [], marker, color="white", markeredgecolor="black", label=text)
    xlabel = X_LABELS[x]
    ax.set(xlabel=xlabel if qax is None else "", ylabel="test success rate", ylim=(-0.02, 1.02), title=title)
    if qax is not None:
        for at in sorted(switches):
            qax.axvline(at, color="grey", linestyle="--", linewidth=0.8)
        moved = any(c.moved is not None and np.isfinite(c.moved).any() for cs in groups.values() for c in cs)
        _finish_quality(qax, xlabel, moved=moved)
    if reference is not None:
        _draw_reference(ax, reference)
    ax.grid(alpha=0.3)
    if groups:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    _save(fig, out)
    return {label: len(seeds[label]) for label in groups}


def _sample(runs: int, seeds: int) -> str:
    """What a mean is over: `n=5`, or `6 runs, 2 seeds` where a group holds several runs of a seed."""
    return f"n={runs}" if runs == seeds else f"{runs} runs, {seeds} seed{'s' if seeds != 1 else ''}"
