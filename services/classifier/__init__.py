"""blepos classifier: annotates obs with per-reading LOS curves from the trained GP model."""

from blepos.runtime.classifier import SERVICE, ClassifierHandler, ClassifierSettings

__all__ = ["SERVICE", "ClassifierHandler", "ClassifierSettings"]
