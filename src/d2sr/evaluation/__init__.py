"""Evaluation of a trained policy on this machine, with no Zenoh and no services: deterministic
test episodes on fresh seeds, the success rate with its 95 % Wilson interval, the mean final
distance, `evaluation.json` and optionally a GIF/MP4 of the first episodes. `d2sr evaluate` and
`d2sr.evaluate` (the Python API) run it.

The policy and the episode loop are the actor workers' own (`d2sr.actor.policy.Policy`,
`d2sr.core.rollout.collect_episode`), fed the checkpoint's actor and normaliser statistics
through the same `PolicyWeights` message the learner broadcasts, so they pass the same checks.

A run directory with no checkpoint.pt but a shipped `policy.pt` (`d2sr.core.shipped_policy`)
is evaluated from that file, through the same path: the same seeds give the same numbers. What
a path names is resolved by `run_dir.locate_policy`, as `d2sr.load_policy` and `d2sr export`
resolve it: a run directory, its checkpoint.pt or policy.pt, or a policy file of another name.

`--ship` writes policy.pt from the checkpoint it evaluates. It is a flag rather than a file
written on every evaluation because evaluate otherwise writes only its JSON (and with --out
leaves the run directory untouched), and because shipping is a deliberate act: the file
written is the very policy this evaluation measured, read from checkpoint.pt once.

An evaluation never replaces an earlier one unasked: where RUN_DIR/evaluation.json (or --out)
exists, evaluate refuses before any episode runs unless --overwrite says to replace it, so a
quick check cannot overwrite a run's shipped 100-episode result.

`--policy zero|random --env ENV` measures the floor a trained policy must beat: all-zero or
uniformly random actions on the same fresh episode seeds, with no run directory.

Modules: `config` (what to evaluate, checked before anything runs), `policies` (who acts),
`rendering` (the env, its frames and the video), `episodes` (the episodes and their result).
"""
