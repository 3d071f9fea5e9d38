"""Benchmark scripts (``python -m cdgs_gen.eval.benchmarks.<name>``): each prints a table of measured ratios, side by
side in one run. They are not tests and are not imported by the library."""
