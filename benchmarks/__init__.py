"""capo_rl.benchmarks: sweeps, tables, figures and speed benchmarks (installed as ``capo_rl.benchmarks``)."""
