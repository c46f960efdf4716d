"""Diagnostics: where a step's time, copies and host syncs go (scripts, as the benchmarks)."""
