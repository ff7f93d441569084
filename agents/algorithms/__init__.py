"""Learning algorithms, one module each (``crowdq``: crowd-ensemble Q-learning with SCG)."""
