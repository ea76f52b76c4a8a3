"""The independent continuous-time safety checker and the run metrics."""
