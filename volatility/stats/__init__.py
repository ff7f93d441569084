"""Pure computations on runs and xarray objects: Q over grids, metrics, the analysis, summaries."""
