"""cdgs_gen.eval: benchmarks and metrics (installed from the top-level ``eval/`` folder)."""
