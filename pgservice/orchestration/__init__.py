"""Orchestration: sweeps on Ray Tune (tuning), the ablation study (ablation)."""
