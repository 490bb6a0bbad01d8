"""Baseline methods; importing this package registers each of them by name."""

from baselines import clls, cv, dto, fln, it, lakd, ori  # noqa: F401
