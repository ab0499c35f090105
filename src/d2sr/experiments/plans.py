"""The plan of one experiment: its runs, the dense prefixes they branch from, in the order they
start, over every point of its --sweep grid and the --devices they spread over."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

from d2sr.core import devices
from d2sr.core.envs import env_spec
from d2sr.core.methods import DENSE, method
from d2sr.experiments.config import ExperimentConfig
from d2sr.experiments.tables import EXPERIMENTS, Variant


@dataclass(frozen=True)
class PlannedRun:
    name: str
    method: str
    dense_reward: str
    noise: float
    seed: int
    epochs: int
    branch_from: str | None = None
    """Name of the prefix run (in the same folder) this run continues."""
    switch_trigger: str = "epoch"
    resets: int = 1
    device: str | None = None
    """The learner's device when the experiment spreads its runs over --devices (None: --device)."""
    settings: tuple[str, ...] = ()
    """Its grid point of the experiment's --sweep: `TABLE.KEY=VALUE` settings over --set's."""
    variant_settings: tuple[str, ...] = ()
    """Its variant's own `TABLE.KEY=VALUE` settings, over the grid point's and --set's."""
    backstop: int = 1
    """Its switch epoch is this many times the experiment's (Variant.backstop)."""

    def line(self, root: Path) -> str:
        text = (
            f"run={root / self.name} method={self.method} dense_reward={self.dense_reward} noise={self.noise:g} "
            f"seed={self.seed} epochs={self.epochs}"
        )
        if (self.switch_trigger, self.resets) != ("epoch", 1):
            text += f" switch_trigger={self.switch_trigger} resets={self.resets}"
        text += f" branch_from={root / self.branch_from}" if self.branch_from else ""
        given = (*self.settings, *self.variant_settings)
        text += f" set={','.join(given)}" if given else ""
        text += f" backstop=x{self.backstop}" if self.backstop != 1 else ""
        return text + (f" device={self.device}" if self.device else "")


def plan(cfg: ExperimentConfig) -> list[PlannedRun]:
    """Every run of the experiment, prefixes first (or seed after seed, `Experiment.by_seed`);
    a prefix only where two or more variants share it (one, with `prefix_alone`): the same
    dense phase up to a fixed switch epoch (a plateau trigger's switch epoch is not known in
    advance)."""
    grid = cfg.grid()
    ordered = [run for point in grid for run in _plan_point(cfg, point, grid_name(point))]
    # Round robin over --devices in launch order, so runs side by side land on different GPUs.
    return [dataclasses.replace(r, device=devices.round_robin(cfg.devices, i)) for i, r in enumerate(ordered)]


def grid_name(point: tuple[str, ...]) -> str:
    """The name part of a grid point, `-polyak0.95-hidden_sizes64x64` ('' without a sweep): run
    names carry their swept values. (No two tables share a setting --sweep may take: the ones
    they share are d2sr train's.)"""
    parts = []
    for item in point:
        key, _, value = item.partition("=")
        value = value.strip().strip("[]").replace(",", "x").replace(" ", "")
        parts.append(f"-{key.partition('.')[2]}{re.sub(r'[^A-Za-z0-9._+-]', '_', value)}")
    return "".join(parts)


def _plan_point(cfg: ExperimentConfig, point: tuple[str, ...], suffix: str) -> list[PlannedRun]:
    """The plan at one grid point: its runs named <label><suffix>-s<seed>, prefixes its own."""
    experiment = EXPERIMENTS[cfg.experiment]
    prefixes: list[PlannedRun] = []
    runs: list[PlannedRun] = []
    by_seed: list[PlannedRun] = []
    for index, seed in enumerate(range(cfg.seed, cfg.seed + cfg.seeds)):
        variants = [v for v in experiment.variants if v.seeds is None or index < v.seeds]
        seed_prefixes, seed_runs = len(prefixes), len(runs)
        shared: dict[tuple[str, float], list[Variant]] = {}
        for v in variants:
            if method(v.method).initial_phase == DENSE and v.switch_trigger == "epoch":
                shared.setdefault((v.dense_reward, v.noise), []).append(v)
        fewest = 1 if experiment.prefix_alone else 2
        branched = {key: members for key, members in shared.items() if len(members) >= fewest and cfg.branch}
        names = {key: _prefix_name(key, seed, suffix, several=len(branched) > 1) for key in branched}
        for key, name in names.items():
            prefixes.append(PlannedRun(name, "dense", key[0], key[1], seed, cfg.switch.switch_epoch, settings=point))
        for v in variants:
            shares = method(v.method).initial_phase == DENSE and v.switch_trigger == "epoch"
            prefix = names.get((v.dense_reward, v.noise)) if shares else None
            own = v.settings
            if v.switch_trigger == "samples" and not env_spec(cfg.env).has_object:
                own += ("train.switch_samples_kind=reached",)  # nothing to move (FetchReach): said, not hidden
            runs.append(
                PlannedRun(
                    f"{v.label}{suffix}-s{seed}", v.method, v.dense_reward, v.noise, seed, cfg.switch.epochs, prefix,
                    v.switch_trigger, v.resets, settings=point, variant_settings=own, backstop=v.backstop,
                )
            )  # fmt: skip
        by_seed += prefixes[seed_prefixes:] + runs[seed_runs:]
    planned = by_seed if experiment.by_seed else prefixes + runs
    return _selected(planned, cfg.variants, suffix)


def _selected(planned: list[PlannedRun], variants: tuple[str, ...], suffix: str) -> list[PlannedRun]:
    """Only the runs of `variants` (all without), and the prefixes they branch from: prefixes are
    planned from every variant, so a subset branches from the same ones the whole would."""
    if not variants:
        return planned
    names = re.compile(rf"({'|'.join(re.escape(v) for v in variants)}){re.escape(suffix)}-s\d+")
    chosen = [r for r in planned if names.fullmatch(r.name)]
    needed = {r.branch_from for r in chosen}
    return [r for r in planned if r in chosen or r.name in needed]


def _prefix_name(key: tuple[str, float], seed: int, suffix: str, *, several: bool) -> str:
    dense_reward, noise = key
    detail = f"-{dense_reward}{f'-noise{noise:g}' if noise else ''}" if several else ""
    return f"prefix{detail}{suffix}-s{seed}"
