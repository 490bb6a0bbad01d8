"""core: what every other part of lengthbench stands on — the truncation protocol, the metrics,
the registry, user errors, presets and the method contract. Imports nothing above it."""
