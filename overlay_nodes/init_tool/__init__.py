"""The key-frame initialisation (the paper's initial steps): align the model, draw cues."""
from .session import InitSession, load_keyframe

__all__ = ['InitSession', 'load_keyframe']
