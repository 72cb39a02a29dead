"""blepos localizer: one particle filter per target; los/obs in, poses out."""

from blepos.runtime.localizer import SERVICE, LocalizerHandler, LocalizerSettings

__all__ = ["SERVICE", "LocalizerHandler", "LocalizerSettings"]
