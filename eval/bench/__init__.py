"""Benchmarks, one module per topic: ``python -m eval.bench.<topic> [--quick] [--json PATH]``."""
