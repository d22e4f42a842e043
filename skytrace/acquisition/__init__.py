"""Acquisition: sources, the catalog, score aggregation and segment selection."""
