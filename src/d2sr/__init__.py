"""d2sr: the D2SR method (dense-to-sparse reward switch with network reset) as a
distributed actor-replay-learner service over Zenoh.

Layers, top to bottom: the umbrella CLI (`d2sr.cli`), the three services (`d2sr.actor`,
`d2sr.replay`, `d2sr.learner`, which never import one another), the shared core
(`d2sr.core`) and the generated wire code (`d2sr.v1`).
"""

__version__ = "0.1.0"
