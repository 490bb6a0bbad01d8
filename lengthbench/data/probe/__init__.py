"""How much does history matter in this data? Simple predictors on the focal agent's own history.

``lengthbench data probe --dataset D`` fits ridge regression and a small MLP on the focal
history truncated to each observation length, scores FDE/ADE on val, and reports the gap
between the shortest and the full length (``docs/probe.md``). Modules: ``features`` (focal
histories → design matrices), ``models`` (ridge, MLP, constant velocity, ADE/FDE), ``histories``
(cache or generator with mechanisms off), ``run`` (the probe and its record), ``report``
(the printed table).
"""

from lengthbench.data.probe.features import STEP_CHANNELS, ChannelScale, FocalHistory, design_matrix
from lengthbench.data.probe.models import MLPConfig, constant_velocity, displacement_errors, fit_mlp, fit_ridge
from lengthbench.data.probe.report import format_table, summary_lines
from lengthbench.data.probe.run import PROBES, RECORD_SCHEMA, ProbeSettings, parse_seeds, probe_histories, run_probe

__all__ = [
    "STEP_CHANNELS",
    "PROBES",
    "RECORD_SCHEMA",
    "ChannelScale",
    "FocalHistory",
    "MLPConfig",
    "ProbeSettings",
    "constant_velocity",
    "design_matrix",
    "displacement_errors",
    "fit_mlp",
    "fit_ridge",
    "format_table",
    "parse_seeds",
    "probe_histories",
    "run_probe",
    "summary_lines",
]
