"""Peak resident memory of one training step (CPU), in a fresh process.

    python benchmarks/peak_memory.py [--method tapd] [--preset paper] [--batch 16]

Builds the method at the preset's size, takes one optimiser step of its first training stage
(TaPD: stage 1, the 5 lengths stacked, + PKD; others: their backbone loss at t_obs) on a batch of
built-in ``sim-av2`` val scenes, and prints the process's peak RSS (``ru_maxrss``) before and
after the step: the difference is what the step itself needs (activations kept for backward,
gradients, the optimiser's state).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="tapd", choices=("tapd", "ori"))
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    import bench_train_step as bts

    from lengthbench.core.presets import get_preset

    ori, tapd = bts._methods(args.preset)
    with tempfile.TemporaryDirectory() as cache:
        batch = bts._batch(cache, args.batch)
    steps = bts._steps(ori, tapd, batch, get_preset(args.preset).grad_clip)
    before = _peak_mib()
    steps[args.method]()
    after_one = _peak_mib()
    steps[args.method]()  # the optimiser's state exists from the first step on
    after_two = _peak_mib()
    params = sum(p.numel() for p in (tapd.oaf if args.method == "tapd" else ori.backbone).parameters())
    print(f"{args.method}, {args.preset} preset ({params / 1e6:.2f} M parameters), batch {args.batch}, CPU: "
          f"peak RSS {before:.0f} MiB before the first step, {after_one:.0f} MiB after it, {after_two:.0f} MiB "
          f"after the second (the step needs ≈ {after_two - before:.0f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
