"""What every agent shares: the run store, its integrity check and locks, replay, stacked
networks and the training driver."""
