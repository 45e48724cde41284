"""The one exception of the experiment workflow."""

from __future__ import annotations


class ExperimentError(Exception):
    """A user error (bad flag, file or hyperparameter), reported as one line."""
