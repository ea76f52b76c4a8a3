"""The package's version (a leaf module, so any layer can record it without importing the front door)."""

__version__ = "0.1.0"  # keep equal to pyproject.toml's
