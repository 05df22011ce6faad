"""Evaluation of the cloth dynamics stage: `cha bench dynamics` (bench: the run and its report) on
held-out sequences (cases), the methods' rollouts (rollouts) and their rows, tables and PNGs
(tables); the baselines it compares (baselines), held-out rollouts (evaluate) and ms/frame at a
vertex count (timing)."""
