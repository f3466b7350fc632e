"""Tracking adapters: the engine's Reporter interface written to MLflow."""
