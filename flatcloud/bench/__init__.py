"""Benchmarks: each prints a table and writes its figures to a file a plot can be drawn from."""
