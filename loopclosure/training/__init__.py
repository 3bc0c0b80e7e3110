"""Training MinkUNeXt-SI: tuples, pair sampler, TSAP loss, multi-staged backprop, DDP, the trainer (spec C)."""
