"""A planned run's settings, and how an existing run directory of its name differs from them.

Finished runs are kept and stopped ones resumed by name, so a run made with other settings
(another experiment's, an older protocol's) would otherwise slip into the comparison unnoticed:
`reuse_conflicts` names each difference before anything starts."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import yaml

from d2sr.core import devices
from d2sr.core.config import ConfigError, plain, read_file, resolve, settings, to_dict
from d2sr.core.run_dir import CONFIG_FILE, read_config
from d2sr.experiments.config import ExperimentConfig
from d2sr.experiments.plans import PlannedRun
from d2sr.training.config import TrainConfig, service_configs

EXPERIMENT_ONLY = settings(ExperimentConfig).keys() - settings(TrainConfig).keys()
"""Settings of the experiment itself, not of its runs."""
NOT_IN_FILE = {"config", "profile", "resume", "hub", "branch_from", "run", "runs_dir", "overrides"}


def planned_settings(cfg: ExperimentConfig, run: PlannedRun, threads: int | None = None) -> dict[str, Any]:
    """The run's settings file: the named plan's service tables, the user's --config tables over
    them, the --set overrides and the run's --sweep values over those, and this run's `train`
    table (the experiment's own settings, the plan's among them)."""
    given: dict[str, Any] = read_file(cfg.config) if cfg.config is not None else {}
    if given and not any(isinstance(v, dict) for v in given.values()):
        given = {"train": given}  # a flat file holds train settings
    _, protocol = cfg.named_defaults()
    data: dict[str, Any] = {table: {k: plain(v) for k, v in values.items()} for table, values in protocol.items()}
    data.pop("train", None)  # in cfg's own settings already, flags over it
    for table, values in given.items():
        data[table] = {**(data.get(table) or {}), **values} if isinstance(values, dict) else values
    overrides = cfg.parse(*cfg.overrides, *run.settings)  # the run's grid point over --set
    for table, values in cfg.parse(*run.variant_settings).items():  # and its variant's own over both
        overrides[table] = {**overrides.get(table, {}), **values}
    for table, values in overrides.items():
        if table != "train":
            data[table] = {**(data.get(table) or {}), **{k: plain(v) for k, v in values.items()}}
    own = {k: v for k, v in to_dict(cfg).items() if k not in EXPERIMENT_ONLY | NOT_IN_FILE}
    own.update(method=run.method, dense_reward=run.dense_reward, noise=run.noise, seed=run.seed, epochs=run.epochs)
    own.update(switch_trigger=run.switch_trigger, resets=run.resets)
    own.update({k: plain(v) for k, v in overrides.get("train", {}).items()})  # swept train settings
    own["switch_epoch"] = own["switch_epoch"] * run.backstop  # as --set or the file left it
    device = run.device or cfg.device
    # `threads` is a CPU learner's share of the machine; a GPU learner takes the GPU's one.
    own["torch_threads"] = cfg.torch_threads or (devices.CUDA_LEARNER_THREADS if devices.is_cuda(device) else threads)
    if run.device is not None:
        own["device"] = run.device
    theirs = {k: v for k, v in (data.get("train") or {}).items() if k.replace("-", "_") not in EXPERIMENT_ONLY}
    data["train"] = {**theirs, **own}  # the experiment's own settings (seeds, ...) are no run's
    return data


REUSE_IGNORES = NOT_IN_FILE - {"profile"} | {
    "epochs", "torch_threads", "device", "log_level", "actors", "zenoh_config", "mode", "connect", "listen",
    "multicast", "track", "restart_budget",
}  # fmt: skip
"""Settings a kept or resumed run may differ in from the plan: where, how long and on what it
runs, not what it computes (a branch computes what its prefix would have)."""
_TRAIN_DEFAULTS = to_dict(TrainConfig())


def resolved_settings(cfg: ExperimentConfig, run: PlannedRun) -> dict[str, dict[str, Any]]:
    """The run's tables as `d2sr train` will resolve them (the command's settings over the
    --config file's, over the profile's). ConfigError, naming the file, for a setting no
    service has: found here, before any run starts, not when that run does."""
    with tempfile.TemporaryDirectory() as tmp:
        plan_file = Path(tmp) / f"{run.name}.yaml"
        plan_file.write_text(yaml.safe_dump(planned_settings(cfg, run)))
        try:
            train = dataclasses.replace(
                resolve(TrainConfig, profile=cfg.profile, config_file=plan_file),
                run=run.name,
                runs_dir=cfg.experiment_dir,
            )
            services = service_configs(train, resuming=False, check=cfg.check_service)
        except ConfigError as err:
            raise ConfigError(str(err).replace(str(plan_file), f"--config {cfg.config}")) from None
    return {
        "train": to_dict(train),
        **{name: to_dict(getattr(services, name)) for name in ("replay", "learner", "actor")},
    }


def reuse_conflicts(cfg: ExperimentConfig, run: PlannedRun, resolved: dict[str, dict[str, Any]]) -> list[str]:
    """How an existing run directory of this name differs from the run the experiment plans
    ('table.setting: has X, planned Y'; none for a new run).

    Compared: every `train` setting but REUSE_IGNORES, and each service setting the --config
    file sets, as `d2sr train` resolves it (`resolved`: the run's resolved_settings)."""
    run_dir = cfg.experiment_dir / run.name
    if not (run_dir / CONFIG_FILE).is_file():
        return []
    stored = read_config(run_dir)
    conflicts = []
    for table, planned in planned_settings(cfg, run).items():
        if table == "train":
            wanted = {k: v for k, v in resolved["train"].items() if k not in REUSE_IGNORES}
            have = {**_TRAIN_DEFAULTS, **(stored.get("train") or {})}  # a setting added later ran at its default
        elif table in resolved and isinstance(planned, dict):
            wanted = {k: resolved[table][k] for k in planned if k in resolved[table]}
            have = stored.get(table) or {}
        else:
            continue  # e.g. a `common` table: spread over the services' tables when the run started
        conflicts += [
            f"{table}.{key}: has {have[key]!r}, planned {want!r}"
            for key, want in wanted.items()
            if key in have and have[key] != want
        ]
    return conflicts
