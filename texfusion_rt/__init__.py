"""texfusion-rt: text-driven mesh texturing with TexFusion (Cao et al., ICCV 2023), without torch.

Submodules are imported lazily so that ``import texfusion_rt`` stays cheap and math modules can be
used without onnxruntime or embreex.

The repository's top-level ``cli/`` and ``export/`` folders are the subpackages
``texfusion_rt.cli`` and ``texfusion_rt.export`` (``package-dir`` in ``pyproject.toml``): a
source checkout is used through ``pip install -e .``, whose editable finder maps them.
"""

from __future__ import annotations

__version__ = "0.1.0"

import importlib as _importlib

from .errors import Cancelled, ConfigError, MeshError, ModelError, OutputError, TexFusionError

_LAZY = {
    "texture_mesh": ("texfusion_rt.pipeline", "texture_mesh"),
    "TexturedAsset": ("texfusion_rt.pipeline", "TexturedAsset"),
    "texture_mesh_group": ("texfusion_rt.lockstep", "texture_mesh_group"),
    "GroupJob": ("texfusion_rt.lockstep", "GroupJob"),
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
