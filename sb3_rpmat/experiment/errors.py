"""The one exception of the experiment workflow (defined with the presets' own, in :mod:`sb3_rpmat.common.errors`)."""

from __future__ import annotations

from sb3_rpmat.common.errors import ExperimentError

__all__ = ["ExperimentError"]
