"""One typed config per service, with the paper's defaults (docs/design.md §4) and a `cpu` profile.

Three modules: `schema` (the dataclasses, their groups and validation), `files` (reading,
migrating and applying settings files; `resolve`), `command_line` (flags, `--set` overrides, a
config as plain data). Every public name is here too: `from d2sr.core.config import X`.

A service config holds the settings groups it shares with others as fields
(`LearnerConfig.switch: SwitchSettings`, `.rewards: MethodSettings`); files, `--set` and the
flags name every setting flat (`epochs`, `learner.epochs`, `--epochs`), as they always have.
"""

from __future__ import annotations

from d2sr.core.config.command_line import (
    NOT_OVERRIDABLE,
    OVERRIDE_TABLES,
    parse_args,
    parse_command,
    parse_overrides,
    plain,
    to_dict,
)
from d2sr.core.config.files import apply, convert, migrate, read_file, resolve, section_of
from d2sr.core.config.schema import (
    DEFAULT_ENV,
    MAX_WARMUP_UPDATES,
    PROFILES,
    RECORDS,
    SECTIONS,
    ActorConfig,
    ConfigError,
    DenseReward,
    EnvId,
    Flat,
    LearnerConfig,
    LogLevel,
    MethodName,
    MethodSettings,
    Profile,
    ProfileChoice,
    RateSettings,
    ReplayConfig,
    ServiceConfig,
    Setting,
    StreamSettings,
    SwitchSettings,
    TransportSettings,
    auto_profile,
    group_of,
    settings,
    with_settings,
)

__all__ = [
    "DEFAULT_ENV",
    "MAX_WARMUP_UPDATES",
    "NOT_OVERRIDABLE",
    "OVERRIDE_TABLES",
    "PROFILES",
    "RECORDS",
    "SECTIONS",
    "ActorConfig",
    "ConfigError",
    "DenseReward",
    "EnvId",
    "Flat",
    "LearnerConfig",
    "LogLevel",
    "MethodName",
    "MethodSettings",
    "Profile",
    "ProfileChoice",
    "RateSettings",
    "ReplayConfig",
    "ServiceConfig",
    "Setting",
    "StreamSettings",
    "SwitchSettings",
    "TransportSettings",
    "apply",
    "auto_profile",
    "convert",
    "group_of",
    "migrate",
    "parse_args",
    "parse_command",
    "parse_overrides",
    "plain",
    "read_file",
    "resolve",
    "section_of",
    "settings",
    "to_dict",
    "with_settings",
]
