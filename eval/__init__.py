"""cdgs_gen.eval: the metrics and ``cdgs-eval`` (installed from the top-level ``eval/`` folder); benchmark scripts
live in :mod:`cdgs_gen.eval.benchmarks`."""
