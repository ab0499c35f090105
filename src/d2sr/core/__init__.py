"""Code that two or more services share: rewards, methods, codec, keys, config, transport,
networks, normaliser, env facts and the episode loop (`rollout`). It imports nothing above it
(tests/test_layers.py names the one import of the learner's checkpoint format still known)."""
