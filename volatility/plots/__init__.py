"""Figures (``plot_*`` returning axes) and movies."""
