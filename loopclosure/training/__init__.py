"""Training MinkUNeXt-SI (spec C): tuples, pair sampler, TSAP loss, multi-staged backprop, DDP, validation
recall, the `trainer.Trainer` loop, the final weights with their loop threshold (`export`) and the run to the
end (`runner`, behind ``loopclosure train`` and ``python -m loopclosure.training``)."""
