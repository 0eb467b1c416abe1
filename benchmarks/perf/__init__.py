"""Performance benchmarks (GPU and CPU): `python -m benchmarks.perf.NAME`."""
