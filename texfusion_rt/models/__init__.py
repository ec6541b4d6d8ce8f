"""Model folders under onnxruntime: manifest, sessions, text encoder, guided UNet, VAE.

``load_model(path, provider=None, threads=None)`` is the entry point; see ``models/README.md``
for the folder format. onnxruntime and tokenizers are imported when a model is loaded, not when
this package is imported.
"""

from __future__ import annotations

from .manifest import FORMAT_VERSION, Manifest, read_manifest
from .model import DEFAULT_MODEL_NAME, MODEL_ENV, Denoiser, Model, default_model, load_model
from .session import THREADS_ENV, available_providers, default_threads, resolve_provider

__all__ = ["FORMAT_VERSION", "Manifest", "read_manifest", "Model", "Denoiser", "load_model",
           "available_providers", "resolve_provider", "default_threads", "THREADS_ENV", "default_model",
           "DEFAULT_MODEL_NAME", "MODEL_ENV"]
