"""Vehicle models behind one interface; `MODELS` maps the scenario's `model` key to its class."""

from __future__ import annotations

from .base import LimitSpec, Model
from .double_integrator import DoubleIntegrator
from .unicycle import Unicycle

MODELS: dict[str, type[Model]] = {cls.name: cls for cls in (Unicycle, DoubleIntegrator)}


def make_model(name: str, dt: float, limits: dict) -> Model:
    """The model called `name` with its limits (defaults filled in)."""
    cls = MODELS[name]
    full = {key: spec.default for key, spec in cls.LIMITS.items()} | dict(limits)
    return cls(dt=dt, limits=full)


__all__ = ["MODELS", "LimitSpec", "Model", "Unicycle", "DoubleIntegrator", "make_model"]
