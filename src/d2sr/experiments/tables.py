"""The experiments' tables (the paper's section VI, and the comparisons beyond it): each one's
figure, its variants (method, dense reward, noise, trigger, seeds) and the protocol it trains
with unless told otherwise."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from d2sr.core.config import Profile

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
