"""nbsdmpc: formation changes of drone swarms with Nash-bargaining distributed MPC."""

__version__ = "0.1.0"
