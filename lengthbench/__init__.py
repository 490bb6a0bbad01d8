"""lengthbench: a benchmark harness for observation-length-robust motion forecasting."""

__version__ = "0.1.0"
