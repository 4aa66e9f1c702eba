"""Evaluation: trajectories (ATE/RPE), meshes (accuracy/completion), loop detection (P/R/F1, recall@K)."""
