"""Benchmarks run by `agrl bench NAME` (see agrl_ros.cli). Each prints its figures; --json ends with one JSON line."""
