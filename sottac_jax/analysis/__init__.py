"""Comparisons of methods, their statistics, the paper's claims and grid, phase timings, results tables."""
