"""Speed benchmarks: the interior-point solver, the per-update cost of each loss, the env and the detector."""
