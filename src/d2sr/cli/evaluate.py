"""`d2sr evaluate RUN_DIR`: the command; what it evaluates and how is `d2sr.evaluation`'s."""

from __future__ import annotations

import json
import os
import sys
from typing import NoReturn

from d2sr.core.config import parse_command
from d2sr.core.python_logging import setup_logging
from d2sr.evaluation.config import EvaluateConfig, EvaluateError
from d2sr.evaluation.episodes import evaluate_policy, summary, write_results
from d2sr.evaluation.policies import load_run
from d2sr.evaluation.rendering import make_env

PROG = "d2sr evaluate"


def fail(message: str) -> NoReturn:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def cli(argv: list[str] | None = None) -> None:
    cfg = parse_command(EvaluateConfig, argv, prog=PROG)
    setup_logging(cfg.log_level)
    if cfg.video is not None:
        # Offscreen rendering without a display; mujoco reads it once, at import.
        os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        loaded = load_run(cfg)
        env = make_env(loaded.spec, video=cfg.video is not None)
    except EvaluateError as err:
        fail(str(err))
    import torch

    torch.set_num_threads(1)  # a 3 x 256 MLP on one observation: more threads only contend
    try:
        result = evaluate_policy(cfg, loaded, env)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; nothing written", file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        env.close()
    written = write_results(cfg, loaded, result)
    if cfg.json:
        print(json.dumps(result))
    else:
        print(summary(result))
        if written:
            print("wrote " + (", ".join(written[:-1]) + " and " if len(written) > 1 else "") + written[-1])
