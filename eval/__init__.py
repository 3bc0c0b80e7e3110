"""The evaluation layer, on top of the others: ground truth, protocols, metrics, baselines, plots, reports and
benchmarks, and the ``loopclosure-eval`` CLI."""
