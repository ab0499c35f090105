"""d2sr-actor: env worker processes under a supervisor, exploration, weights client,
evaluation and the episode publisher."""
