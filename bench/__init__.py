"""Benchmarks: each bench_<stage>.py prints a ratio against the relevant bound."""
