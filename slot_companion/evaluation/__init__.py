"""Benchmarks, lockstep runs against the in-process SITL, metrics (tr P, ATE, RPE), tables, plots."""
