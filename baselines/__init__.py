"""Baseline methods; importing this package registers each of them by name."""

from baselines import cv, it, ori  # noqa: F401
