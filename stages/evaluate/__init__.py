"""Evaluate: mesh metrics against the ground truth and image metrics against held-out views."""
from stages.evaluate.config import EvaluateConfig
from stages.evaluate.run import EvaluateResult, run_evaluate

__all__ = ["EvaluateConfig", "EvaluateResult", "run_evaluate"]
