"""sb3-rpmat: the Role-Guided Prioritized Multi-Agent Transformer for Stable-Baselines3."""

__version__ = "0.1.0"
