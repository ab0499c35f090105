"""Settings files: reading a TOML or YAML file (`read_file`), settings an earlier d2sr wrote as
today's (`migrate`), one service's table of them (`section_of`), typed into a config
(`apply`, `convert`), and a config resolved from its defaults, profile, file and overrides
(`resolve`).

Precedence, lowest first: the dataclass defaults (the paper), the profile, the config file
(TOML or YAML), `--set TABLE.KEY=VALUE` overrides (`d2sr train`, `d2sr experiment`), the
command's own flags. A config file may be flat (keys of one service) or hold tables `common`,
`replay`, `actor`, `learner`, `train`; unknown tables and keys are errors, in a file and in
`--set` alike. Every table is flat: a setting's key is its name, whichever group holds it.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from d2sr.core.config.schema import PROFILES, RECORDS, SECTIONS, ConfigError, ServiceConfig, settings, with_settings
from d2sr.core.envs import ENVS, env_spec

C = TypeVar("C", bound=ServiceConfig)


def read_file(path: Path) -> dict[str, Any]:
    """The mapping in a TOML (.toml) or YAML (.yaml/.yml) file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        if path.suffix == ".toml":
            data = tomllib.loads(path.read_text())
        elif path.suffix in (".yaml", ".yml"):
            data = yaml.safe_load(path.read_text()) or {}
        else:
            raise ConfigError(f"config file {path}: use .toml, .yaml or .yml")
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"config file {path}: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a table of settings at top level")
    return migrate(data, str(path))


def migrate(data: dict[str, Any], source: str) -> dict[str, Any]:
    """Settings written by an earlier d2sr, as today's (a run's config.yaml, so old runs resume).

    - `no_multicast` (a flag that read `--no-no-multicast` when a file set it) became
      `multicast`, its opposite, in every table.
    - The replay's `samples_per_insert` (sampled transitions per inserted transition) became
      `updates_per_episode`, the same rate counted in the learner's batches: updates_per_episode
      = samples_per_insert * episode_steps / batch_size. The train table, which had no rate,
      gets it too. ConfigError naming the setting where it cannot be worked out.
    - The replay's `batch_size` (its limiter counted sampled transitions) went: the limiter
      counts batches. An `error_buffer` given then was in transitions and becomes
      error_buffer / batch_size updates."""
    data = _renamed_multicast(data)
    replay = data.get("replay")
    if not isinstance(replay, dict) or not {"samples_per_insert", "batch_size"} & replay.keys():
        return data
    replay = dict(replay)
    learner = data.get("learner") if isinstance(data.get("learner"), dict) else {}
    train = data.get("train") if isinstance(data.get("train"), dict) else {}
    batch = replay.pop("batch_size", None) or learner.get("batch_size")
    migrated = {**data, "replay": replay}
    if isinstance(replay.get("error_buffer"), int | float) and isinstance(batch, int) and batch > 0:
        replay["error_buffer"] = replay["error_buffer"] / batch
    if "samples_per_insert" not in replay:
        return migrated
    old = replay.pop("samples_per_insert")
    env = replay.get("env") or learner.get("env") or train.get("env")
    if not isinstance(old, int | float) or not isinstance(batch, int) or env not in ENVS:
        raise ConfigError(
            f"{source}: replay.samples_per_insert={old!r} (an earlier version's setting) cannot be migrated to "
            "updates_per_episode: it needs a number, the learner's batch_size and the env"
        )
    rate = round(float(old) * env_spec(env).episode_steps / batch, 6)
    replay.setdefault("updates_per_episode", rate)
    if isinstance(data.get("train"), dict):
        migrated["train"] = {**train, "updates_per_episode": train.get("updates_per_episode", rate)}
    return migrated


def _renamed_multicast(data: dict[str, Any]) -> dict[str, Any]:
    def table(values: dict[str, Any]) -> dict[str, Any]:
        if "no_multicast" not in values:
            return values
        values = dict(values)
        values.setdefault("multicast", not values.pop("no_multicast"))
        return values

    return {k: table(v) if isinstance(v, dict) else v for k, v in table(data).items()}


def section_of(data: Mapping[str, Any], section: str, fields: set[str], source: str) -> dict[str, Any]:
    """The settings of `section` in file data: `common` plus the section's own table, or the
    whole mapping where the file has no tables. Unknown tables or keys raise ConfigError."""
    if not any(isinstance(v, dict) for k, v in data.items() if k not in RECORDS):
        return {k: v for k, v in data.items() if k not in RECORDS}
    unknown = [k for k in data if k not in SECTIONS + RECORDS]
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {unknown}; expected {list(SECTIONS)}")
    common = {k: v for k, v in (data.get("common") or {}).items() if k in fields}
    return {**common, **(data.get(section) or {})}


def apply(cfg: C, values: Mapping[str, Any], source: str) -> C:
    """`cfg` with `values` (flat settings, as a file names them) applied, each in the group that
    holds it; unknown keys and ill-typed values raise ConfigError."""
    known = settings(type(cfg))
    changes: dict[str, Any] = {}
    for key, value in values.items():
        name = key.replace("-", "_")
        if name not in known:
            raise ConfigError(f"{source}: unknown {cfg.section} setting {key!r}; known: {', '.join(sorted(known))}")
        changes[name] = convert(value, known[name].hint, f"{source}: {key}")
    return with_settings(cfg, changes)


def convert(value: Any, hint: Any, where: str) -> Any:
    """A file value as the field's type (lists to tuples, str to Path), or ConfigError."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert(value, arg, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(convert(v, args[0], where) for v in value)
    if hint is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a path string, got {value!r}")
        return Path(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported setting type {hint}")


def resolve(
    cls: type[C],
    *,
    profile: str = "paper",
    config_file: Path | None = None,
    section: str | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    base: Mapping[str, Mapping[str, Any]] | None = None,
) -> C:
    """Defaults, then the profile, then `base` (a named plan's tables: ServiceConfig.named_defaults),
    then the config file, then `overrides` (parse_overrides' tables), for one service config class."""
    section = section or cls.section
    cfg = cls(profile=profile)  # type: ignore[arg-type]
    cfg = apply(cfg, PROFILES[profile].get(section, {}), f"profile {profile!r}")
    if base and base.get(section):
        cfg = apply(cfg, base[section], "the named plan")
    if config_file is not None:
        values = section_of(read_file(config_file), section, set(settings(cls)), str(config_file))
        values = {k: v for k, v in values.items() if k.replace("-", "_") not in ("profile", "config")}
        cfg = apply(cfg, values, str(config_file))
    if overrides and overrides.get(section):
        cfg = apply(cfg, overrides[section], "--set")
    return dataclasses.replace(cfg, config=config_file)
