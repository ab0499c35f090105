"""The experiments' tables (the paper's section VI) and the plan of one: its runs, the dense
prefixes they branch from, in the order they start."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from d2sr.core import devices
from d2sr.core.config import Profile
from d2sr.core.envs import env_spec
from d2sr.core.methods import DENSE, method

if TYPE_CHECKING:
    from d2sr.cli.experiment.config import ExperimentConfig

ExperimentName = Literal[
    "baselines", "ablation", "dense-rewards", "noise", "adaptive", "push-120", "pick-200", "push-ablation"
]
PAPER_NOISE = 0.01


@dataclass(frozen=True)
class Variant:
    label: str
    """Run directories are <label>-s<seed>; the figure groups by it."""
    method: str
    dense_reward: str = "r3"
    noise: float = 0.0
    switch_trigger: str = "epoch"
    resets: int = 1
    seeds: int | None = None
    """At most this many seeds, the first ones (None: every seed of the experiment)."""
    settings: tuple[str, ...] = ()
    """`TABLE.KEY=VALUE` settings of this variant's runs alone (over the grid point's); a prefix it
    branches from is shared and does not get them, so they must not act before the switch."""
    backstop: int = 1
    """Its switch epoch, the backstop of its trigger, is this many times the experiment's."""


@dataclass(frozen=True)
class Protocol:
    """The settings a named plan brings: `d2sr experiment NAME` trains its runs as they were
    specified without repeating them; a --config file, --set and flags override them."""

    profile: Profile | None = None
    """Its profile where the command leaves --profile at auto (None: auto's choice)."""
    settings: tuple[str, ...] = ()
    """`TABLE.KEY=VALUE` settings: the experiment's own (`train.epochs=120`) and its services'."""


def _protocol(env: str, epochs: int, switch_epoch: int, seeds: int) -> Protocol:
    """The single-process protocol of push-120 (docs/results.md): batch 256, 40 updates per
    episode, 30 test episodes an epoch, each finished run evaluated on 100 episodes."""
    return Protocol("cpu", (
        f"train.env={env}", f"train.epochs={epochs}", f"train.switch_epoch={switch_epoch}", f"train.seeds={seeds}",
        "train.updates_per_episode=40", "train.target_clip=reward", "train.evaluate_episodes=100",
        "learner.eval_episodes=30",
    ))  # fmt: skip


@dataclass(frozen=True)
class Experiment:
    figure: str
    """The paper's figure it reproduces."""
    variants: tuple[Variant, ...]
    by_seed: bool = False
    """Plan seed after seed (its prefix, then its runs in variant order) instead of every prefix
    first: each seed's runs are done, and its prefix's large files needed, within a few hours."""
    prefix_alone: bool = False
    """A prefix even where one variant alone would branch from it: two shorter runs survive a
    stop better than one long one, and the prefix can serve variants added later."""
    protocol: Protocol = Protocol()
    """What it trains with unless told otherwise (none: d2sr train's defaults)."""


EXPERIMENTS: dict[str, Experiment] = {
    "baselines": Experiment("Fig. 2", (Variant("dense", "dense"), Variant("sparse", "sparse"), Variant("d2s", "d2s"), Variant("d2sr", "d2sr"))),
    "ablation": Experiment("Fig. 3", (Variant("d2s", "d2s"), Variant("d2s-recompute", "d2s-recompute"), Variant("d2s-reset", "d2s-reset"), Variant("d2sr", "d2sr"))),
    "dense-rewards": Experiment("Fig. 4", (*(Variant(f"d2sr-{r}", "d2sr", dense_reward=r) for r in ("r1", "r2", "r3", "r4")), Variant("sparse", "sparse"))),
    # R_d^2, the paper's pick of the dense rewards; noise on states and rewards, and Dense without it.
    "noise": Experiment("Fig. 5", (
        Variant("dense", "dense", "r2", PAPER_NOISE), Variant("d2s", "d2s", "r2", PAPER_NOISE),
        Variant("d2sr", "d2sr", "r2", PAPER_NOISE), Variant("no-noise", "dense", "r2", 0.0),
    )),
    # Beyond the paper: switch when the dense phase plateaus, and reset again when the sparse one
    # does; switch on the replay's sample-quality counts (from scratch: the switch epoch is not
    # known in advance; backstop twice the switch epoch, so a slow dense phase may switch later
    # as well as earlier); warm up after the reset, 20,000 updates (10 epochs' worth).
    "adaptive": Experiment("beyond the paper", (
        Variant("d2sr", "d2sr"), Variant("d2sr-plateau", "d2sr", switch_trigger="plateau"),
        Variant("d2sr-plateau-resets", "d2sr", switch_trigger="plateau", resets=3), Variant("sparse", "sparse"),
        Variant("d2sr-samples", "d2sr", switch_trigger="samples", seeds=3, backstop=2),
        Variant("d2sr-warmup", "d2sr", seeds=3, settings=("train.reset_warmup_updates=20000",)),
    )),
    # The comparison that decides (docs/results.md, push-120): D2SR and Sparse on every seed,
    # Dense and D2S on the first three, seed after seed.
    "push-120": Experiment("Fig. 2 at the authors' single-process update rate", (
        Variant("d2sr", "d2sr"), Variant("sparse", "sparse"), Variant("dense", "dense", seeds=3),
        Variant("d2s", "d2s", seeds=3),
    ), by_seed=True, prefix_alone=True, protocol=_protocol("FetchPush-v4", 120, 40, 5)),
    # The paper's second task (docs/results.md, pick-200): D2SR and Sparse on every seed, D2SR
    # warming up after the reset on the first three, branched from D2SR's prefixes.
    "pick-200": Experiment("Fig. 2 (right) on FetchPickAndPlace at the single-process update rate", (
        Variant("d2sr", "d2sr"), Variant("sparse", "sparse"),
        Variant("d2sr-warmup", "d2sr", seeds=3, settings=("train.reset_warmup_updates=20000",)),
    ), by_seed=True, prefix_alone=True, protocol=_protocol("FetchPickAndPlace-v4", 200, 40, 5)),
    # Fig. 3's two components apart at push-120's protocol (docs/results.md, push-ablation):
    # recompute without the reset, and the reset without recompute, from one prefix per seed.
    "push-ablation": Experiment("Fig. 3 at the single-process update rate", (
        Variant("d2s-recompute", "d2s-recompute"), Variant("d2s-reset", "d2s-reset"),
    ), by_seed=True, protocol=_protocol("FetchPush-v4", 120, 40, 3)),
}  # fmt: skip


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
            prefixes.append(PlannedRun(name, "dense", key[0], key[1], seed, cfg.switch_epoch, settings=point))
        for v in variants:
            shares = method(v.method).initial_phase == DENSE and v.switch_trigger == "epoch"
            prefix = names.get((v.dense_reward, v.noise)) if shares else None
            own = v.settings
            if v.switch_trigger == "samples" and not env_spec(cfg.env).has_object:
                own += ("train.switch_samples_kind=reached",)  # nothing to move (FetchReach): said, not hidden
            runs.append(
                PlannedRun(
                    f"{v.label}{suffix}-s{seed}", v.method, v.dense_reward, v.noise, seed, cfg.epochs, prefix,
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
