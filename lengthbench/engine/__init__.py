"""engine: trains and scores methods — the trainer, the evaluator, the runner (lock → reuse →
train → evaluate → record), run records and locks. Imports core, data and backbones."""
