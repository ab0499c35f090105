"""`d2sr router`: the command's arguments; the router is `d2sr.router`'s. Also run as
`python -m d2sr.cli.router`."""

from __future__ import annotations

import sys
from dataclasses import dataclass

import zenoh

from d2sr.core.config import ConfigError, LogLevel, TransportSettings, parse_command
from d2sr.core.python_logging import setup_logging
from d2sr.router import run_router


@dataclass
class RouterConfig(TransportSettings):
    """Run a Zenoh router for multi-host runs.

    `--config FILE.json5` is taken as the Zenoh config (the same as --zenoh-config). Set
    RUST_LOG=zenoh::net::routing::interceptor::access_control=trace to see ACL decisions.

    Examples:
      d2sr router --config deploy/router.json5
      d2sr router --zenoh-config deploy/router.json5 --listen tcp/0.0.0.0:7447
    """

    log_level: LogLevel = "info"
    """Logging level."""

    def validate(self) -> None:
        self.validate_transport()
        if self.zenoh_config is None and not self.listen:
            raise ConfigError("give --zenoh-config FILE (see deploy/router.json5) or --listen ENDPOINT")


def cli(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    for i, arg in enumerate(argv[:-1]):
        if arg == "--config" and argv[i + 1].endswith((".json5", ".json")):
            argv[i] = "--zenoh-config"  # a router's config is Zenoh's own
    zenoh.init_log_from_env_or("error")  # RUST_LOG shows the router's (ACL) decisions
    cfg = parse_command(RouterConfig, argv, prog="d2sr router")
    setup_logging(cfg.log_level, "d2sr-router")
    sys.exit(run_router(cfg))


if __name__ == "__main__":
    cli()
