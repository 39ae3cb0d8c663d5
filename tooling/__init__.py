"""The offline tooling: what builds, generates and measures scenes, never imported by the server.

``cameras``, ``problems``, ``venue`` and ``views`` generate frames with ground truth for the
tests and the benchmarks alike (neither imports the other).
"""
