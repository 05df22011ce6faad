"""Benchmarks: `cha bench NAME` (one module per stage; see cha_ros/bench.py)."""
