"""The expected errors: what the command line reports as one line instead of a traceback.

A leaf: it imports nothing of navlearn's, so every module can raise these.
"""

from __future__ import annotations


class WorldError(ValueError):
    """A world file that cannot be used; the message names the file, the field and the problem."""


class NoiseError(ValueError):
    """A noise spec that cannot be used; the message names the key and the problem."""


class SpecError(ValueError):
    """A quantiser spec that cannot be used."""


class RecordingError(ValueError):
    """A recording that cannot be read or used (missing, empty, foreign, wrong phase...)."""


class FieldError(RecordingError):
    """A recording whose metadata holds a value navlearn never writes (a forged or damaged
    field): refused, never taken for a run to make again."""


class PolicyError(ValueError):
    """A policy file (recording or .npy Q-table) that cannot be used."""


class PlotError(ValueError):
    """Input that cannot be plotted (a table of the wrong shape, a run without a curve...)."""


class OutputError(ValueError):
    """An output that must not be written (it names one of the command's inputs)."""


class ViewerError(RuntimeError):
    """The rerun viewer cannot be started (none installed where we look, no display...)."""


EXPECTED: tuple[type[BaseException], ...] = (
    WorldError,
    NoiseError,
    SpecError,
    RecordingError,
    PolicyError,
    PlotError,
    OutputError,
    ViewerError,
    FileExistsError,
    FileNotFoundError,
    IsADirectoryError,
    PermissionError,
)
