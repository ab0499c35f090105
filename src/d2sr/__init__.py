"""d2sr: the D2SR method (dense-to-sparse reward switch with network reset) as a
distributed actor-replay-learner service over Zenoh.

Layers, top to bottom: the umbrella CLI (`d2sr.cli`), the three services (`d2sr.actor`,
`d2sr.replay`, `d2sr.learner`, which never import one another), the shared core
(`d2sr.core`) and the generated wire code (`d2sr.v1`). The Python API (`d2sr.api`): a trained
policy out of a run and its evaluation, `action, _ = d2sr.load_policy(path).predict(obs)`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from d2sr.core.version import __version__

__all__ = ["PolicyError", "TrainedPolicy", "__version__", "evaluate", "load_policy"]

if TYPE_CHECKING:
    from d2sr.api import PolicyError, TrainedPolicy, evaluate, load_policy


def __getattr__(name: str) -> Any:
    # Imported on first use: `d2sr --version` and the services need no torch or MuJoCo for it.
    if name in ("PolicyError", "TrainedPolicy", "evaluate", "load_policy"):
        from d2sr import api

        return getattr(api, name)
    raise AttributeError(f"module 'd2sr' has no attribute {name!r}")
