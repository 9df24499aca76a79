"""Benchmark suites of `sunpatrol bench` and the synthetic cities they (and tests) use."""
