"""Layer 2: ground truth, protocols, metrics, baselines, plots, reports and benchmarks."""
