"""Benchmarks: run by make targets, results written to bench/results/."""
