"""The per-task pictures of a movie, each beside the shared map panel
(:mod:`volatility.plots.canvas`) or its traces: :mod:`.swingup` (the cart-pole and its
decision-change map), :mod:`.gym_env` (a gymnasium environment's own picture beside its
decision map) and :mod:`.walker` (a box-action environment beside its action and critic-spread
traces). :mod:`volatility.plots.movies` picks one per run and writes the movie."""
