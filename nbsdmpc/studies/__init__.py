"""Comparisons, sweeps, convergence studies, the benchmark and Table 1."""
