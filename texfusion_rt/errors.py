"""Project errors. Each carries one line that names the file and what is wrong.

The CLI turns any :class:`TexFusionError` into that line on stderr and exit status 2.

They are raised only where user input enters (a mesh file, a model folder, a setting, an output
path). A broken internal contract (arrays of the wrong shape passed between our own functions) is
a bug: it raises ``ValueError`` or ``AssertionError`` and shows its traceback.
"""

from __future__ import annotations


class TexFusionError(Exception):
    """Base class: bad input that the user can fix. ``str(err)`` is the one-line message."""


class MeshError(TexFusionError):
    """The mesh file is unreadable, empty or geometrically unusable."""


class ModelError(TexFusionError):
    """A model folder is malformed, tampered with or incompatible."""


class ConfigError(TexFusionError):
    """An option or configuration value is invalid."""


class OutputError(TexFusionError):
    """An output path cannot be written."""


class Cancelled(Exception):
    """A run stopped because its ``cancel`` event was set (not bad input: no exit status 2).

    Raised by :func:`~texfusion_rt.pipeline.texture_mesh` at the next camera-step or stage after
    ``cancel.set()``; nothing has been written.
    """
