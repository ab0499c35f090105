"""Code that two or more services share: rewards, methods, codec, keys, config, transport,
networks, normaliser and env facts. It imports nothing from the services."""
