"""texfusion-rt: text-driven mesh texturing with TexFusion (Cao et al., ICCV 2023), without torch.

Submodules are imported lazily so that ``import texfusion_rt`` stays cheap and math modules can be
used without onnxruntime or embreex.
"""

from __future__ import annotations

__version__ = "0.1.0"

import importlib as _importlib
from pathlib import Path as _Path

from .errors import Cancelled, ConfigError, MeshError, ModelError, OutputError, TexFusionError

# Installed, the repository's top-level cli/ and export/ folders are the subpackages
# texfusion_rt.cli and texfusion_rt.export (pyproject's package-dir). Imported straight from a
# source checkout (python -m from the repository root, nothing installed), they sit beside this
# package instead: a last-resort finder maps exactly those two names there.
_checkout = _Path(__file__).resolve().parent.parent
if (_checkout / "pyproject.toml").is_file() and (_checkout / "cli" / "main.py").is_file():
    import sys as _sys

    class _CheckoutSubpackages:
        """Finds ``texfusion_rt.cli`` / ``texfusion_rt.export`` in a source checkout."""

        dirs = {"texfusion_rt.cli": _checkout / "cli", "texfusion_rt.export": _checkout / "export"}

        @classmethod
        def find_spec(cls, name, path=None, target=None):
            folder = cls.dirs.get(name)
            if folder is None:
                return None
            import importlib.util

            return importlib.util.spec_from_file_location(
                name, folder / "__init__.py", submodule_search_locations=[str(folder)]
            )

    if not any(getattr(f, "__name__", "") == "_CheckoutSubpackages" for f in _sys.meta_path):
        _sys.meta_path.append(_CheckoutSubpackages)

_LAZY = {
    "texture_mesh": ("texfusion_rt.pipeline", "texture_mesh"),
    "TexturedAsset": ("texfusion_rt.pipeline", "TexturedAsset"),
    "load_mesh": ("texfusion_rt.mesh", "load_mesh"),
    "load_model": ("texfusion_rt.models", "load_model"),
    "load_config": ("texfusion_rt.config", "load_config"),
    "TextureConfig": ("texfusion_rt.config", "TextureConfig"),
}


def __getattr__(name: str):
    """The public API, imported on first use: ``texfusion_rt.texture_mesh(...)``."""
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(_importlib.import_module(module), attr)
    raise AttributeError(f"module 'texfusion_rt' has no attribute {name!r}")


__all__ = [
    *_LAZY,
    "__version__",
    "TexFusionError",
    "MeshError",
    "ModelError",
    "ConfigError",
    "OutputError",
    "Cancelled",
]
