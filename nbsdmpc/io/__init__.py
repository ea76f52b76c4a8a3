"""Run directories, trajectory files and exports to drone-show formats."""
