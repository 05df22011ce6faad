"""Evaluation of the cloth dynamics stage: `cha bench dynamics` (bench), the baselines it compares
(baselines), held-out rollouts (evaluate) and ms/frame at a vertex count (timing)."""
