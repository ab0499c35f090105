"""d2sr-learner: TD3 from the replay, normaliser, epochs and evaluation bookkeeping, the
dense-to-sparse switch and network reset, and the weights publisher."""
