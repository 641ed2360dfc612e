"""roverd benchmarks: `make bench` (python -m bench) runs every bench_*.py and prints its numbers."""
