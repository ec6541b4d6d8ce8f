"""texfusion-rt: text-driven mesh texturing with TexFusion (Cao et al., ICCV 2023), without torch.

Submodules are imported lazily so that ``import texfusion_rt`` stays cheap and math modules can be
used without onnxruntime or embreex.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import ConfigError, MeshError, ModelError, OutputError, TexFusionError

__all__ = [
    "__version__",
    "TexFusionError",
    "MeshError",
    "ModelError",
    "ConfigError",
    "OutputError",
]
