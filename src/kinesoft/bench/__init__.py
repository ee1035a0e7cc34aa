"""Benchmarks (kept out of the test suite). `kinesoft bench sim` -> run_bench_sim."""

from kinesoft.bench.sim import BenchSimConfig, run_bench_sim

__all__ = ["BenchSimConfig", "run_bench_sim"]
