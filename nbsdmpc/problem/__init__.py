"""The task as data: scenario files, formation patterns, the reference, target assignment, disturbances, faults."""
