"""Scenes: the prepared-scene model and the loaders of source formats."""
from stages.scene.model import Scene, View

__all__ = ["Scene", "View"]
