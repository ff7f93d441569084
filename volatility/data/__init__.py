"""Reading runs of every format version, records, state grids, windows and decision models."""
