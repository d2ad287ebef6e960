"""Benchmarks (``frepd bench ...``): they print numbers and write JSON; tests never time."""
