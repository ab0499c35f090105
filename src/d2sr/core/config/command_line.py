"""The command line: a service's flags over its resolved settings (`parse_args`), a tool's own
options (`parse_command`), `--set TABLE.KEY=VALUE` items as typed tables (`parse_overrides`),
and a config as the plain data a file holds (`plain`, `to_dict`).

tyro reads the flags; a nested settings group (`LearnerConfig.switch`) is marked `Flat`
(tyro.conf.OmitArgPrefixes), so its flags are its fields' names: `--epochs`, `--switch-epoch`.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import tyro

from d2sr.core.config.files import C, convert, resolve
from d2sr.core.config.schema import ConfigError, ServiceConfig, auto_profile, settings

OVERRIDE_TABLES = ("train", "replay", "actor", "learner")
NOT_OVERRIDABLE = ("config", "profile", "overrides")
"""Settings a `--set` cannot give: the file and profile are read before the overrides, and an
override does not override overrides."""


def parse_overrides(
    items: Sequence[str], classes: Mapping[str, type], flag: str = "--set"
) -> dict[str, dict[str, Any]]:
    """`TABLE.KEY=VALUE` items as typed tables, each value read as its setting's type (a list
    as `[a, b]` or `a,b`; `null` for none). `classes`: each table's config class. ConfigError
    naming `flag` and the item for a malformed one, an unknown table or key, or a bad value."""
    tables: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        table, dot, name = key.strip().partition(".")
        name = name.replace("-", "_")
        if not sep or not dot or not table or not name:
            raise ConfigError(f"{flag} {item!r}: expected TABLE.KEY=VALUE, e.g. learner.batch_size=512")
        if table not in classes:
            raise ConfigError(f"{flag} {item!r}: unknown table {table!r}; expected one of {list(classes)}")
        flat = settings(classes[table])
        known = sorted(setting for setting in flat if setting not in NOT_OVERRIDABLE)
        if name not in known:
            raise ConfigError(f"{flag} {item!r}: unknown {table} setting {name!r}; known: {', '.join(known)}")
        if name in tables.get(table, {}):
            raise ConfigError(f"{flag} {item!r}: {table}.{name} is given twice")
        where = f"{flag} {table}.{name}"
        hint = flat[name].hint
        tables.setdefault(table, {})[name] = convert(_from_text(text.strip(), hint, where), hint, where)
    return tables


def _from_text(text: str, hint: Any, where: str) -> Any:
    """A command-line value as the plain data a config file would hold for a setting of type `hint`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if text.lower() in ("null", "none", "~") and type(None) in args:
            return None
        return _from_text(text, next(a for a in args if a is not type(None)), where)
    if origin is tuple:
        inner = text[1:-1] if text.startswith("[") and text.endswith("]") else text
        return [_from_text(part.strip(), args[0], where) for part in inner.split(",") if part.strip()]
    if hint is bool:
        words = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}
        if text.lower() not in words:
            raise ConfigError(f"{where}: expected true or false, got {text!r}")
        return words[text.lower()]
    for number in (int, float):
        if hint is number:
            try:
                return number(text)
            except ValueError:
                kind = "an integer" if number is int else "a number"
                raise ConfigError(f"{where}: expected {kind}, got {text!r}") from None
    return text  # str, Path, a Literal's choices: convert checks them


def parse_args(cls: type[C], argv: Sequence[str] | None = None, *, prog: str, description: str | None = None) -> C:
    """Parse a service's command line into its config: profile and config file first, then
    every flag over them. Exits with status 2 and a clear message on any bad setting, so
    nothing starts with a bad argument."""
    argv = list(sys.argv[1:] if argv is None else argv)
    description = description or cls.__doc__
    first = tyro.cli(cls, args=argv, prog=prog, description=description)
    try:
        named_profile, base = first.named_defaults()
        profile = named_profile if first.profile == "auto" and named_profile else first.profile
        if profile == "auto":  # the device the file and the flags give, not the default's
            given = resolve(
                cls, profile="paper", config_file=first.config, overrides=first.override_tables(), base=base
            )
            device = tyro.cli(cls, default=given, args=argv, prog=prog, description=description).profile_device()
            profile = auto_profile(device)
        defaults = resolve(cls, profile=profile, config_file=first.config, overrides=first.override_tables(), base=base)
        cfg = tyro.cli(cls, default=defaults, args=argv, prog=prog, description=description)
        cfg = dataclasses.replace(cfg, profile=profile)  # an explicit `--profile auto` too: the one it stands for
        cfg.validate()
    except ConfigError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    return cfg


def plain(value: Any) -> Any:
    """A setting's value as a config file holds it (paths as strings, tuples as lists)."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple | list):
        return [plain(v) for v in value]
    return value


T = TypeVar("T")


def parse_command(cls: type[T], argv: Sequence[str] | None = None, *, prog: str, description: str | None = None) -> T:
    """Parse a tool command's own options (no profile, settings file or run name: those are
    the services'), then its `validate()`; exit 2 with the message on a bad one, before
    anything starts."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = tyro.cli(cls, args=argv, prog=prog, description=description or cls.__doc__)
    try:
        cfg.validate()  # type: ignore[attr-defined]
    except ConfigError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    return cfg


def to_dict(cfg: ServiceConfig) -> dict[str, Any]:
    """Plain data, flat as a config file holds it (for the resolved config file of a run)."""
    return {name: plain(setting.get(cfg)) for name, setting in settings(type(cfg)).items()}
