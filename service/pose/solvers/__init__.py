"""Minimal solvers: pure functions that return every candidate pose."""
