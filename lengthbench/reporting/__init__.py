"""reporting: tables, plots, efficiency probes and statistics, made from run records only.

- ``methods``: labels, row order and ablation variants, read from the method classes (registry).
- ``tables/``: one registry of table kinds (``tables.kinds``) and the kinds, cell model, rendering.
- ``plots``: error versus length, the short-to-full gap, scene figures.
- ``efficiency/``: parameter, FLOP and latency probes and the ``efficiency`` command.
- ``statistics``: tests of a best's lead (seed-level Welch, or paired over scenarios with one seed), Holm.

Imports core and engine's records; data and backbones for the probes' scenes and the scene
figure; ``engine.runner`` only where a trained model is loaded (``efficiency.command``,
``plots.load_trained_method``).
"""
