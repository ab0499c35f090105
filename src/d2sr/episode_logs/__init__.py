"""Tools over the replay's MCAP episode logs (the format itself is `d2sr.core.episode_log`):
a summary of what they hold (`summary`, `d2sr inspect`), their episodes re-published onto the bus
(`republish`, `d2sr replay-log`), and their steps rewarded (`steps`) for a Foxglove view
(`foxglove`) and a Minari dataset (`minari_dataset`, both `d2sr export-log`).

Not Python's logging, which is `d2sr.core.python_logging`.
"""
