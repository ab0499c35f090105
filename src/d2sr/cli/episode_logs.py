"""`d2sr inspect` and `d2sr replay-log`: the commands' arguments over MCAP episode logs; the
work is `d2sr.episode_logs`'."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro
from mcap.writer import MCAP0_MAGIC

from d2sr.core.config import ConfigError, ServiceConfig, parse_args, parse_command
from d2sr.core.python_logging import setup_logging
from d2sr.episode_logs.republish import republish
from d2sr.episode_logs.summary import summarise


def check_mcap_files(files: tuple[Path, ...]) -> None:
    if not files:
        raise ConfigError("give at least one MCAP file")
    for f in files:
        if not Path(f).is_file():
            raise ConfigError(f"no such MCAP file: {f}")
        with open(f, "rb") as handle:
            if handle.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise ConfigError(f"{f}: not an MCAP file (d2sr-replay --record writes them: episodes*.mcap)")


@dataclass
class InspectConfig:
    """Summarise MCAP episode logs: episodes, envs, actors, phases, success rate, the replay's
    sample-quality indicators (episodes that moved the object, that reached the goal), time span.

    Examples:
      d2sr inspect runs/default/episodes.mcap
      d2sr inspect runs/exp/episodes*.mcap
    """

    files: Annotated[tyro.conf.Positional[tuple[Path, ...]], tyro.conf.arg(metavar="MCAP...")]
    """MCAP files written by d2sr-replay --record."""

    def validate(self) -> None:
        check_mcap_files(self.files)


def inspect_cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(InspectConfig, argv, prog="d2sr inspect")
    print(summarise(list(cfg.files)))


@dataclass
class ReplayLogConfig(ServiceConfig):
    """Re-publish logged episodes onto the bus, to feed a fresh replay or another run.

    Episodes go to d2sr/<run>/episodes/<actor id> with reliable, blocking puts, once a replay of
    the run is alive. By default they keep the recorded pace.

    Examples:
      d2sr replay-log runs/default/episodes.mcap --run fresh --fast
      d2sr replay-log old.mcap --rate 20      # 20 episodes per second
    """

    files: Annotated[tyro.conf.Positional[tuple[Path, ...]], tyro.conf.arg(metavar="MCAP...")] = ()
    """MCAP files written by d2sr-replay --record."""
    rate: float | None = None
    """Episodes per second (default: the recorded pace)."""
    fast: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """As fast as the bus takes them."""
    timeout: float = 30.0
    """Seconds to wait for a replay of the run to be alive."""

    def validate(self) -> None:
        super().validate()
        check_mcap_files(self.files)
        if self.rate is not None and not self.rate > 0:
            raise ConfigError(f"rate must be > 0 episodes/s, got {self.rate}")
        if self.rate is not None and self.fast:
            raise ConfigError("give --rate or --fast, not both")


def replay_log_cli(argv: list[str] | None = None) -> None:
    cfg = parse_args(ReplayLogConfig, argv, prog="d2sr replay-log", description=ReplayLogConfig.__doc__)
    setup_logging("warning")
    sys.exit(republish(cfg, cfg.files, rate=cfg.rate, fast=cfg.fast, timeout=cfg.timeout))
