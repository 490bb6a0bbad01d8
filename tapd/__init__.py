"""TaPD: Observation-Adaptive Forecaster (OAF, with PS and PKD) + Temporal Backfilling Module (TBM).

Importing this package registers the methods ``tapd``, ``tapd-oaf`` and ``tapd-ps``
(``tapd.method``). Modules: ``oaf`` (the shared backbone, batched multi-length forward),
``pkd`` (adjacent-length feature distillation), ``schedule`` (the PKD weight α), ``tbm``
(the backfilling network and its loss), ``completion`` (completed histories).
Stacking several lengths of one window in a batch lives in ``lengthbench.backbones.multilength``.
"""

from tapd import (  # noqa: F401
    claims,  # registers the paper's claims (lengthbench claims)
    completion,
    oaf,
    pkd,
    schedule,
    tables,  # noqa: F401,E402  (registers TaPD's table kinds: ablation, combination, backfill)
    tbm,
)
from tapd.method import TaPD, TaPDOAF, TaPDPS  # noqa: F401

__all__ = ["TaPD", "TaPDOAF", "TaPDPS"]
