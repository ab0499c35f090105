"""Plug-ins: a user's dense reward or env spec, named `MODULE:NAME` or, from an installed
package's entry points, by NAME alone (docs/design.md §1, "Your own task").

- A dense reward (`--dense-reward`, group `d2sr.rewards`) is a function of the next state,
  `f(*, observation, achieved_goal, desired_goal) -> rewards`: each argument a `[B, ...]` float
  array, the result `[B]`. Optional `low` and `high` attributes bound its per-step value, for the
  TD target clip; without them its rows are not clipped.
- An env spec (`--env-spec`, group `d2sr.envs`) is a `d2sr.core.envs.EnvSpec` of a goal-conditioned
  Gymnasium env the table does not know; importing its module registers the env id.

A bad plug-in is refused by name before anything trains (`PluginError`): a module that does
not import, a name that is not there, a function with the wrong signature, or, on a probe batch
drawn from the env's own observation space, a result of the wrong shape or dtype or with
non-finite values. What was loaded is recorded (`Found.provenance`): its `MODULE:NAME` and the
version of the package it came from.
"""

from __future__ import annotations

import importlib
import importlib.metadata as metadata
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from d2sr.core.envs import ENVS, EnvSpec
from d2sr.core.python_logging import one_line

REWARD_GROUP = "d2sr.rewards"
ENV_GROUP = "d2sr.envs"
REWARD_ARGS = ("observation", "achieved_goal", "desired_goal")
"""The keyword arguments a dense reward plug-in is called with."""
PROBE_ROWS = 16


class PluginError(ValueError):
    """A plug-in that cannot be used; the message names it and the problem."""


@dataclass(frozen=True)
class Found:
    """A loaded plug-in: what it was asked for by, where it lives, and the package it came from."""

    ref: str
    """As given: `MODULE:NAME`, or an entry point's NAME."""
    target: str
    """Where it lives, `MODULE:NAME`."""
    obj: Any
    package: str | None
    """The installed distribution that provides it (None: a module on the path, not a package)."""
    version: str | None

    def provenance(self) -> dict[str, str]:
        """What config.yaml and the episode log's metadata record of it."""
        return {"plugin": self.target, "package": self.package or "", "version": self.version or ""}


def is_reference(ref: str) -> bool:
    """A `MODULE:NAME` reference (not an entry point's bare NAME)."""
    return ":" in ref


def has_entry_point(name: str, group: str) -> bool:
    """Whether an installed package offers an entry point `name` in `group`."""
    return any(ep.name == name for ep in metadata.entry_points(group=group))


def find(ref: str, group: str, option: str) -> Found:
    """The object `ref` names: `MODULE:NAME` imported, or the entry point NAME of `group`.
    PluginError (naming `option`, the flag it came by) if there is none."""
    if is_reference(ref):
        module_name, _, name = ref.partition(":")
        if not module_name or not name:
            raise PluginError(f"{option} {ref!r}: expected MODULE:NAME (e.g. mypackage.rewards:shaped)")
        try:
            module = importlib.import_module(module_name)
        except Exception as err:  # a plug-in's import can fail in any way: say which and how
            raise PluginError(f"{option} {ref!r}: module {module_name!r} does not import: {one_line(err)}") from err
        obj = module
        for part in name.split("."):
            if not hasattr(obj, part):
                raise PluginError(f"{option} {ref!r}: module {module_name!r} has no {name!r}")
            obj = getattr(obj, part)
        package = _distribution_of(module_name)
        return Found(ref, ref, obj, package, _version(package))
    points = [ep for ep in metadata.entry_points(group=group) if ep.name == ref]
    if not points:
        known = sorted({ep.name for ep in metadata.entry_points(group=group)})
        installed = f"installed: {', '.join(known)}" if known else "no installed package provides one"
        raise PluginError(f"{option} {ref!r}: no plug-in of that name in entry-point group {group!r} ({installed})")
    if len({ep.value for ep in points}) > 1:
        where = ", ".join(sorted(f"{ep.value} ({_dist_name(ep)})" for ep in points))
        raise PluginError(f"{option} {ref!r}: more than one installed package provides it: {where}")
    point = points[0]
    try:
        obj = point.load()
    except Exception as err:
        raise PluginError(f"{option} {ref!r}: entry point {point.value!r} does not load: {one_line(err)}") from err
    package = _dist_name(point)
    return Found(ref, point.value, obj, package, _version(package))


# --- dense rewards -------------------------------------------------------------------------


@dataclass(frozen=True)
class RewardPlugin:
    """A dense reward plug-in, checked: its function, its bounds (+-inf where it gives none)."""

    found: Found
    fn: Callable[..., Any]
    low: float
    high: float

    @property
    def bounded(self) -> bool:
        return math.isfinite(self.low) or math.isfinite(self.high)


def load_reward(ref: str, option: str = "--dense-reward") -> RewardPlugin:
    """The dense reward `ref` names, its signature and bounds checked (not yet on a probe batch:
    `probe_reward`, which needs the env)."""
    found = find(ref, REWARD_GROUP, option)
    fn = found.obj
    if not callable(fn):
        raise PluginError(f"{option} {ref!r}: {found.target} is a {type(fn).__name__}, not a function")
    _check_signature(fn, ref, option)
    low, high = (_bound(fn, attr, ref, option) for attr in ("low", "high"))
    low, high = (-math.inf if low is None else low), (math.inf if high is None else high)
    if low > high:
        raise PluginError(f"{option} {ref!r}: its low bound {low} is above its high bound {high}")
    return RewardPlugin(found, fn, low, high)


def call_reward(plugin: RewardPlugin, observation: np.ndarray, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The plug-in's reward of each row as float32, its result checked as on the probe batch:
    `[B]`, a float dtype, finite. PluginError otherwise: nothing trains on a reward it did not
    compute as promised."""
    ref = plugin.found.ref
    try:
        out = plugin.fn(observation=observation, achieved_goal=achieved, desired_goal=goal)
    except Exception as err:
        raise PluginError(f"dense reward {ref!r} raised: {one_line(err)}") from err
    rows = len(observation)
    result = np.asarray(out)
    if result.shape != (rows,):
        raise PluginError(f"dense reward {ref!r} returned shape {result.shape} for {rows} rows; expected ({rows},)")
    if not np.issubdtype(result.dtype, np.floating):
        raise PluginError(f"dense reward {ref!r} returned dtype {result.dtype}; expected a float array")
    if not np.isfinite(result).all():
        bad = int((~np.isfinite(result)).sum())
        raise PluginError(f"dense reward {ref!r} returned {bad} non-finite values of {rows}")
    return result.astype(np.float32, copy=False)


def probe_reward(plugin: RewardPlugin, observation_space: Any, rows: int = PROBE_ROWS, seed: int = 0) -> None:
    """Call the plug-in on `rows` states drawn from the env's own (Gymnasium Dict) observation
    space; PluginError if the result is not as promised."""
    observation_space.seed(seed)
    draws = [observation_space.sample() for _ in range(rows)]
    batch = {key: np.stack([d[key] for d in draws]).astype(np.float32) for key in REWARD_ARGS}
    call_reward(plugin, batch["observation"], batch["achieved_goal"], batch["desired_goal"])


def _check_signature(fn: Callable[..., Any], ref: str, option: str) -> None:
    try:
        signature = inspect.signature(fn)
    except (TypeError, ValueError):  # a builtin without a signature: the probe call decides
        return
    params = signature.parameters.values()
    takes = {p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    if any(p.kind is p.VAR_KEYWORD for p in params):
        takes |= set(REWARD_ARGS)
    required = {p.name for p in params if p.default is p.empty and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    missing = [a for a in REWARD_ARGS if a not in takes]
    extra = sorted(required - set(REWARD_ARGS))
    if missing or extra or any(p.kind is p.POSITIONAL_ONLY and p.default is p.empty for p in params):
        raise PluginError(
            f"{option} {ref!r}: takes {signature}; a dense reward is called as "
            "f(*, observation, achieved_goal, desired_goal) -> rewards"
        )


def _bound(fn: Any, attr: str, ref: str, option: str) -> float | None:
    value = getattr(fn, attr, None)
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise PluginError(f"{option} {ref!r}: its {attr!r} attribute {value!r} is not a number") from None
    if math.isnan(number):
        raise PluginError(f"{option} {ref!r}: its {attr!r} attribute is NaN")
    return number


# --- env specs ---------------------------------------------------------------------------


def load_env_spec(ref: str, option: str = "--env-spec") -> tuple[EnvSpec, Found]:
    """The env spec `ref` names, checked against the env it describes (made once: its module's
    import registered it), and added to the env table so every part of the run finds it."""
    found = find(ref, ENV_GROUP, option)
    spec = found.obj
    if not isinstance(spec, EnvSpec):
        raise PluginError(f"{option} {ref!r}: {found.target} is a {type(spec).__name__}, not a d2sr.core.envs.EnvSpec")
    known = ENVS.get(spec.env_id)
    if known is not None and known != spec:
        raise PluginError(f"{option} {ref!r}: {spec.env_id} is in d2sr's env table with other facts: {known}")
    for what, columns in (("gripper", spec.gripper), ("object", spec.object_columns)):
        if columns is None:
            continue
        start, stop = columns
        if not (0 <= start < stop <= spec.obs_dim) or stop - start != spec.goal_dim:
            raise PluginError(
                f"{option} {ref!r}: {what} columns {columns} must be {spec.goal_dim} columns (goal_dim) of the "
                f"{spec.obs_dim} of the observation"
            )
    try:
        env = gym.make(spec.env_id)
    except Exception as err:
        raise PluginError(f"{option} {ref!r}: gymnasium cannot make {spec.env_id!r}: {one_line(err)}") from err
    try:
        _check_against_env(spec, env, ref, option)
    finally:
        env.close()
    ENVS[spec.env_id] = spec
    return spec, found


def _check_against_env(spec: EnvSpec, env: gym.Env, ref: str, option: str) -> None:
    space = env.observation_space
    keys = getattr(space, "spaces", {})
    if not all(key in keys for key in REWARD_ARGS):
        raise PluginError(
            f"{option} {ref!r}: {spec.env_id} is not goal-conditioned: its observations are not a dict of "
            f"{', '.join(REWARD_ARGS)}"
        )
    actual = {
        "obs_dim": keys["observation"].shape[-1],
        "goal_dim": keys["desired_goal"].shape[-1],
        "act_dim": env.action_space.shape[-1] if env.action_space.shape else None,
        "episode_steps": env.spec.max_episode_steps if env.spec is not None else None,
    }
    wrong = [f"{k} {getattr(spec, k)} (the env: {v})" for k, v in actual.items() if getattr(spec, k) != v]
    if wrong:
        raise PluginError(f"{option} {ref!r}: the spec does not match {spec.env_id}: {', '.join(wrong)}")


# --- provenance ----------------------------------------------------------------------------


def _dist_name(point: metadata.EntryPoint) -> str | None:
    dist = getattr(point, "dist", None)
    return dist.name if dist is not None else None


def _distribution_of(module_name: str) -> str | None:
    top = module_name.split(".")[0]
    names = metadata.packages_distributions().get(top, [])
    return names[0] if names else None


def _version(package: str | None) -> str | None:
    if package is None:
        return None
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None
