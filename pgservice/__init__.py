"""pgservice: experiment orchestration for policy-gradient RL (REINFORCE, actor-critic)."""

__version__ = "0.1.0"
