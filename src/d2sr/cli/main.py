"""`d2sr COMMAND ...`: the umbrella command over the three services."""

from __future__ import annotations

import sys
from collections.abc import Callable

COMMANDS: dict[str, tuple[str, str]] = {
    # name: (module:function, one-line summary)
    "train": ("d2sr.cli.train:cli", "train on this machine: replay, learner and actors as local processes"),
    "switch": ("d2sr.cli.operations:switch_cli", "switch a running learner from the dense to the sparse reward now"),
    "status": ("d2sr.cli.operations:status_cli", "one screen of which services are alive and how they are doing"),
    "inspect": ("d2sr.cli.episode_logs:inspect_cli", "summarise MCAP episode logs"),
    "export-log": ("d2sr.cli.export_log:cli", "an episode log as Foxglove plots it: one message per step"),
    "replay-log": ("d2sr.cli.episode_logs:replay_log_cli", "re-publish logged episodes onto the bus"),
    "experiment": ("d2sr.cli.experiment:cli", "run one of the paper's comparisons over seeds"),
    "plot": ("d2sr.cli.plot:cli", "plot mean ± std test success of run directories by method"),
    "evaluate": ("d2sr.cli.evaluate:cli", "test a run's checkpoint on fresh seeds: success rate, 95% CI, video"),
    "export": ("d2sr.cli.export:cli", "a run's actor with its normalisers as ONNX or TorchScript, checked"),
    "report": ("d2sr.cli.report:cli", "an experiment folder's figure and report.md tables, read from its runs"),
    "router": ("d2sr.cli.router:cli", "run a Zenoh router (ACL, TLS, credentials) from a JSON5 config"),
}

USAGE = """usage: d2sr COMMAND [OPTIONS]

D2SR: TD3 + HER trained with a dense reward, switched to the sparse reward with a network
reset, run as Zenoh services (d2sr-replay, d2sr-learner, d2sr-actor).

commands:
{commands}

`d2sr COMMAND --help` shows a command's options and examples; `d2sr --version` the version.
"""


def _load(target: str) -> Callable[[list[str]], None]:
    module, function = target.split(":")
    return getattr(__import__(module, fromlist=[function]), function)


def cli(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    listing = "\n".join(f"  {name:<11} {summary}" for name, (_, summary) in COMMANDS.items())
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE.format(commands=listing))
        sys.exit(0 if argv else 2)
    if argv[0] in ("-V", "--version"):
        from d2sr import __version__

        print(f"d2sr {__version__}")  # the one version: pyproject's, as the runs' provenance records it
        sys.exit(0)
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"d2sr: error: unknown command {name!r}; one of: {', '.join(COMMANDS)}", file=sys.stderr)
        sys.exit(2)
    _load(COMMANDS[name][0])(rest)


if __name__ == "__main__":
    cli()
