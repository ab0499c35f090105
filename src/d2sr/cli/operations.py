"""`d2sr switch` and `d2sr status`: the commands; their work on the running system is
`d2sr.operations`'."""

from __future__ import annotations

import sys

from d2sr.core.config import parse_args
from d2sr.core.python_logging import setup_logging
from d2sr.operations import OperatorConfig, status, switch


def switch_cli(argv: list[str] | None = None) -> None:
    """d2sr switch [--run NAME] [--timeout S]"""
    cfg = parse_args(
        OperatorConfig,
        argv,
        prog="d2sr switch",
        description="Switch a running learner from the dense to the sparse reward now (its method decides "
        "whether rewards are recomputed and networks reset).\n\nExamples:\n  d2sr switch\n"
        "  d2sr switch --run exp1 --timeout 30\n  d2sr switch --zenoh-config deploy/clients/operator.json5",
    )
    setup_logging("warning")
    sys.exit(switch(cfg))


def status_cli(argv: list[str] | None = None) -> None:
    """d2sr status [--run NAME]"""
    cfg = parse_args(
        OperatorConfig,
        argv,
        prog="d2sr status",
        description="One screen: which services are alive, replay size and rates, the episodes the replay "
        "received from each actor and the gaps in each one's sequence, learner epoch, updates, success and phase, "
        "actors and their steps/s.\n\nExamples:\n  d2sr status\n  d2sr status --run exp1",
    )
    setup_logging("warning")
    sys.exit(status(cfg))
