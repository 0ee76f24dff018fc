"""Benchmark scripts (make bench, make sweeps)."""
