"""reporting: tables, plots, efficiency probes and statistics, made from run records only.
Imports core and engine's records (and data/backbones for the efficiency probes' scenes)."""
