"""d2sr-replay: storage of raw episodes, HER sampling with rewards computed on read,
reward phases, the rate limiter, MCAP logging and statistics."""
