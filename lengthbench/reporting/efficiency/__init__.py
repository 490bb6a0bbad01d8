"""Efficiency probes: parameters, FLOPs and latency of each method's inference path per length.

``lengthbench efficiency --methods it,tapd --lengths 10,20,30,40`` writes one efficiency record
(``<runs>/<dataset>/efficiency/<backbone>-<size>-<device>-b<batch>.json``) that the
``efficiency`` table reads (``lengthbench.reporting.tables.efficiency``).

- **Scenes.** A fixed, versioned set: the first ``--scenes`` samples (windows ending at
  ``t_obs``) of the dataset's ``val`` split (``SCENES_VERSION``). Built-in datasets fix them by
  their seeds and the generator's source digest, real ones by the reader's sorted order; the
  record holds that identity and every scene's id and agent and lane counts. Batches of
  ``--batch-size`` consecutive scenes are cropped to their own largest scene (``collate``).
- **Parameters** (each tensor once). ``params``: everything in
  ``Method.inference_module(obs_len)``, i.e. what must be deployed to serve that length (TaPD:
  OAF + TBM below ``t_obs``, OAF alone at ``t_obs``; IT: the model of that length).
  Listed apart: ``params_not_on_path`` (the method's modules that this length does not run:
  IT's other models, TaPD's TBM at ``t_obs``) and ``params_training_only`` (parameters on the
  path that do not influence the prediction at this length, found by one backward pass from the
  prediction with random weights: DeMo's auxiliary heads that only feed losses, e.g. Laplace
  scales, the dense and mode-query heads and the other agents' head, and the length-specific
  norm rows of the other trained lengths). ``params_effective`` = ``params`` minus those.
- **FLOPs** (floating-point operations; a multiply-add counts 2, these are not MACs) of one
  forward pass of ``inference_module`` on one batch, mean over the scene batches.
  ``torch.utils.flop_counter.FlopCounterMode`` counts matrix products, convolutions and
  attention (CPU's fused attention kernel is given torch's own SDPA formula; PyTorch's fused
  ``nn.MultiheadAttention`` fast path is switched off while counting so that its projections
  and attention are seen; it is the same arithmetic). DeMo's selective scan and norms are
  element-wise, which FlopCounterMode ignores, so a second dispatch mode beneath it counts every
  element-wise op that FlopCounterMode could not decompose further: one FLOP per output element
  (``_ELEMENTWISE_COST`` for fused ops such as ``addcmul``), reductions one per input element.
  Data movement (views, copies, indexing, ``cat`` …) costs nothing. Any other op is
  *uncounted*; it is priced at one FLOP per element it reads or writes (a lower bound), and
  when that exceeds ``UNCOUNTED_LIMIT`` of the total, or an uncounted op looks like a hidden
  matrix product (``_HIDDEN_MATMUL``), the probe raises instead of reporting a number that
  misses real work. FLOPs are counted on the CPU (before moving to ``--device``), where every
  op is an ATen op; optional CUDA kernels (``mamba_ssm``) would be invisible to the counter.
- **Latency.** Median and p90 (nearest rank) in milliseconds over ``--repeats`` timed forward
  passes per scene batch, after ``--warmup`` untimed ones, under ``torch.inference_mode``, with
  ``torch.cuda.synchronize`` around each timed pass on a GPU. All (method, length) cases are
  timed **interleaved** (round r times every case once), so slow drift of a shared machine
  affects them alike and ratios between methods stay meaningful. Device, dtype, threads and
  torch version are recorded.

Methods run untrained unless a complete run record with the same config hash and seed exists
(efficiency does not depend on weights); the record says which (``trained``).

Modules: ``scenes`` (the scene set), ``params``, ``flops``, ``latency`` (one measurement each),
``probe`` (all three for every method × length, and the record), ``command`` (the command:
record lookup, summary, ratios, and its argparse wrapper). This package re-exports their public
names.
"""

from lengthbench.reporting.efficiency.command import ratio_lines, run_efficiency
from lengthbench.reporting.efficiency.flops import UNCOUNTED_LIMIT, FlopCount, count_flops
from lengthbench.reporting.efficiency.latency import measure_latency, summarise, time_interleaved
from lengthbench.reporting.efficiency.params import ParamCount, count_parameters, parameter_usage
from lengthbench.reporting.efficiency.probe import (
    RECORD_SCHEMA,
    EfficiencyRow,
    environment,
    probe_methods,
    write_record,
)
from lengthbench.reporting.efficiency.scenes import DEFAULT_SCENES, SCENES_VERSION, SceneSet, load_scene_set

__all__ = [
    "EfficiencyRow", "FlopCount", "ParamCount", "SceneSet", "count_parameters", "count_flops",
    "parameter_usage", "measure_latency", "summarise", "time_interleaved", "load_scene_set", "probe_methods",
    "environment", "write_record", "ratio_lines", "run_efficiency", "SCENES_VERSION",
    "DEFAULT_SCENES", "UNCOUNTED_LIMIT", "RECORD_SCHEMA",
]
