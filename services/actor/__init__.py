"""d2sr-actor: env worker processes under a supervisor, exploration, weights client,
evaluation and the episode publisher."""

EXIT_NO_SESSION = 3
"""Exit code of a worker that could not open its Zenoh session (the supervisor may give up).
Here, not in either module, because both need it and the supervisor must not import the worker
(torch, MuJoCo and Zenoh load only in the forked workers)."""
