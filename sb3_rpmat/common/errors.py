"""The package's user errors: each is reported as one line that says what to change."""

from __future__ import annotations


class ExperimentError(Exception):
    """A user error (an unknown preset, a keyword a preset does not take, a bad flag, file or
    hyperparameter), reported as one line."""


class UnknownPresetError(ExperimentError, KeyError):
    """An algorithm name that is not a preset (an :class:`ExperimentError` and a ``KeyError``)."""

    def __str__(self) -> str:  # KeyError would print the repr of the message
        return str(self.args[0]) if self.args else ""


class PresetKeyError(ExperimentError, TypeError):
    """A keyword argument that a preset does not take, does not use, or that would make it another
    preset (an :class:`ExperimentError` and, as Python's own for an unknown keyword, a ``TypeError``)."""
