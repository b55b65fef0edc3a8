"""Benchmarks (``doughlab bench ...``): each measures, prints a table and writes JSON."""
