"""The engine: config, pure math, batched policies, rollouts, lifecycle and trainer.

Nothing in this package imports Ray or MLflow; those are adapters around it.
"""
