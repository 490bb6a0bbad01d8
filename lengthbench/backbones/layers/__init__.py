"""Building blocks of the backbones: norms, Mamba, attention blocks, MLPs, the lane encoder."""
