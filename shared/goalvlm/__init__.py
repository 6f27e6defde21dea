"""GoalVLM: cooperative multi-agent zero-shot open-vocabulary object-goal navigation."""

__version__ = "0.1.0"
