"""Evaluation: a trained-size model at every length over 1,000 scenes (issue 15: ≤ 1 min on 2 cores).

    python -m pytest benchmarks/bench_evaluate.py --benchmark-enable -s -p no:cacheprovider

Ori at the ``quick`` size (weights as built: evaluation costs the same whatever they are), the 5
AV2 lengths, batch 64, on the built-in val split repeated to 1,000 scene evaluations, with the
machine's threads (2 on this project's machines). Each batch's lane encoding is shared by the 5
lengths (``backbones.base.shared_lanes``); the line also times the same evaluation with one lane
encoding per length, interleaved, for the saving. Run on an otherwise idle machine.
"""

from __future__ import annotations

import torch
from _bench import interleaved, report, timed_only

import lengthbench.engine.evaluate as evaluation
from lengthbench.core.config import RunConfig
from lengthbench.data.cache import load_split
from lengthbench.engine.runner import build_method

SCENES, TARGET_S = 1000, 60.0


def test_evaluate_1000_scenes_at_5_lengths(benchmark, tmp_path, monkeypatch) -> None:
    timed_only(benchmark)
    torch.manual_seed(0)
    val = load_split("sim-av2", "val", log=None)
    data = [val[i % len(val)] for i in range(SCENES)]
    method = build_method(RunConfig.parse(method="ori", dataset="sim-av2", preset="quick"))[0]
    lengths = method.protocol.lengths

    def shared():
        evaluation.evaluate(method, data, method.protocol, lengths, batch_size=64, progress=None)

    def per_length():
        with monkeypatch.context() as patch:
            patch.setattr(evaluation, "LANE_MEMO_KEY", "no lane memo")
            evaluation.evaluate(method, data, method.protocol, lengths, batch_size=64, progress=None)

    benchmark.pedantic(shared, rounds=1, iterations=1, warmup_rounds=0)
    seconds = interleaved({"shared": shared, "per_length": per_length}, rounds=2, warmup=0)
    ratio, cpu_ratio = seconds.ratio("per_length", "shared")
    report(benchmark, f"evaluate ori (quick size), {SCENES} scenes x {len(lengths)} lengths, "
                      f"{torch.get_num_threads()} threads: {seconds['shared']:.1f} s (target <= {TARGET_S:.0f} s: "
                      f"{'met' if seconds['shared'] <= TARGET_S else 'NOT met'}); one lane encoding per length "
                      f"{seconds['per_length']:.1f} s; per-length / shared",
           ratio, f"shared <= {TARGET_S} s", seconds["shared"] <= TARGET_S, cpu_ratio,
           shared_s=round(seconds["shared"], 2), per_length_s=round(seconds["per_length"], 2))
