"""capo_rl.algos: TorchRL-style trainer scripts and their configs (installed as ``capo_rl.algos``)."""
