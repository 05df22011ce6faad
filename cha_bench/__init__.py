"""Benchmarks run as `cha bench NAME` (one module per stage, each with main(argv) -> int)."""
