"""Benchmarks behind scripts/bench_*; each writes docs/results/<name>.md and .json."""
