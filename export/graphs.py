"""torch modules whose ``forward`` is exactly one exported graph, and the ONNX export of each.

Names and dynamic axes come from :mod:`texfusion_rt.models.graphs`, the descriptor the runtime
checks against. All graphs are exported with ``torch.onnx.export(..., dynamo=True)`` at opset
>= 18 (opset 17 yields a UNet that onnxruntime rejects); graphs whose weights exceed 2 GB are
written with external data (``<file>.data`` beside the graph).
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import torch

from texfusion_rt.errors import ConfigError
from texfusion_rt.models.graphs import GraphSpec

log = logging.getLogger(__name__)

MIN_OPSET = 18
EXTERNAL_DATA_BYTES = 2 * 1024**3 - 64 * 1024**2  # protobuf's 2 GB limit, with some headroom


class TextEncoderGraph(torch.nn.Module):
    """input_ids (B, 77) int64 -> last_hidden_state (B, 77, D): the CLIP text transformer's
    final-layer-normed hidden states, which SD2 uses as cross-attention context (its
    checkpoint already drops OpenCLIP's last layer: 23 layers)."""

    def __init__(self, text_encoder: torch.nn.Module):
        super().__init__()
        self.text_encoder = text_encoder

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.text_encoder(input_ids=input_ids, return_dict=False)[0]


class UNetGraph(torch.nn.Module):
    """sample (B, 5, h, w) [latent x_t channels 0-3, depth channel 4], timestep (B,) int64,
    encoder_hidden_states (B, 77, D) -> noise_pred (B, 4, h, w) = epsilon_theta."""

    def __init__(self, unet: torch.nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, sample, timestep, encoder_hidden_states):
        return self.unet(sample, timestep, encoder_hidden_states=encoder_hidden_states,
                         return_dict=False)[0]


class VaeEncoderGraph(torch.nn.Module):
    """image (B, 3, H, W) in [-1, 1] -> (mean, logvar) each (B, 4, H/8, W/8) of the posterior
    q(z|x), unscaled; logvar clamped to [-30, 20] as ``DiagonalGaussianDistribution`` does.
    Sampling z = mean + exp(logvar/2) * n happens in numpy with the run's generator."""

    def __init__(self, vae: torch.nn.Module):
        super().__init__()
        self.vae = vae

    def forward(self, image):
        h = self.vae.encoder(image)
        if getattr(self.vae, "quant_conv", None) is not None:
            h = self.vae.quant_conv(h)
        mean, logvar = torch.chunk(h, 2, dim=1)
        return mean, torch.clamp(logvar, -30.0, 20.0)


class VaeDecoderGraph(torch.nn.Module):
    """latent (B, 4, h, w), unscaled (z / scaling_factor) -> image (B, 3, 8h, 8w), not clamped."""

    def __init__(self, vae: torch.nn.Module):
        super().__init__()
        self.vae = vae

    def forward(self, latent):
        return self.vae.decode(latent, return_dict=False)[0]


class ControlNetGraph(torch.nn.Module):
    """sample (B, 4, h, w), timestep (B,), encoder_hidden_states (B, 77, D), controlnet_cond
    (B, 3, 8h, 8w) -> the ControlNet's down residuals and mid residual at conditioning scale 1."""

    def __init__(self, controlnet: torch.nn.Module):
        super().__init__()
        self.controlnet = controlnet

    def forward(self, sample, timestep, encoder_hidden_states, controlnet_cond):
        down, mid = self.controlnet(sample, timestep, encoder_hidden_states=encoder_hidden_states,
                                    controlnet_cond=controlnet_cond, conditioning_scale=1.0,
                                    return_dict=False)
        return (*down, mid)


class UNetResidualGraph(torch.nn.Module):
    """The SD1.5 UNet with ControlNet residuals added: sample (B, 4, h, w), timestep (B,),
    encoder_hidden_states (B, 77, D), then the down residuals and the mid residual (the order of
    :func:`texfusion_rt.models.graphs.controlnet_residuals`) -> noise_pred (B, 4, h, w)."""

    def __init__(self, unet: torch.nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, sample, timestep, encoder_hidden_states, *residuals):
        return self.unet(sample, timestep, encoder_hidden_states=encoder_hidden_states,
                         down_block_additional_residuals=residuals[:-1],
                         mid_block_additional_residual=residuals[-1], return_dict=False)[0]


def _dynamic_shapes(spec: GraphSpec) -> tuple:
    """torch.export dynamic shapes, positional, from the descriptor's named axes (string dims).
    Derived axes (``"height/2"``) are left to the tracer (``Dim.AUTO``): they equal the UNet's
    inner sizes, which torch.export works out itself."""
    out = []
    for t in spec.inputs:
        axes = {i: (torch.export.Dim.AUTO if "/" in d else d) for i, d in enumerate(t.shape)
                if isinstance(d, str)}
        out.append(axes or None)
    return tuple(out)


def _strip_metadata(path: Path) -> None:
    """Drop what the dynamo exporter records for debugging (per-node stack traces and names of
    torch modules in ``metadata_props``, doc strings, intermediate ``value_info``): it is over half
    of a small graph's bytes and holds absolute paths, which would make exports differ by machine.
    Weights stay where they are (external data untouched)."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)

    def clean(graph):
        del graph.value_info[:]
        graph.doc_string = ""
        for node in graph.node:
            del node.metadata_props[:]
            node.doc_string = ""
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.GRAPH:
                    clean(attr.g)
                for sub in attr.graphs:
                    clean(sub)

    clean(model.graph)
    del model.metadata_props[:]
    model.doc_string = ""
    for fn in model.functions:
        for node in fn.node:
            del node.metadata_props[:]
    onnx.save(model, str(path))


def _nest_varargs(module: torch.nn.Module, shapes: tuple) -> tuple:
    """torch.export sees ``forward(a, b, *rest)`` as ``(a, b, rest)``: nest the trailing shapes."""
    import inspect

    params = list(inspect.signature(module.forward).parameters.values())
    if not params or params[-1].kind is not inspect.Parameter.VAR_POSITIONAL:
        return shapes
    n = len(params) - 1
    return tuple(shapes[:n]) + (tuple(shapes[n:]),)


def export_graph(module: torch.nn.Module, example: tuple, spec: GraphSpec, path: Path,
                 opset: int = MIN_OPSET) -> list[Path]:
    """Export ``module`` called on ``example`` to ``path`` with ``spec``'s names and dynamic
    axes. Returns the files written (the graph, plus ``<name>.data`` when weights exceed 2 GB)."""
    if opset < MIN_OPSET:
        raise ConfigError(f"--opset {opset}: need >= {MIN_OPSET} (opset 17 gives a UNet ORT rejects)")
    n_bytes = sum(p.numel() * p.element_size() for p in module.parameters())
    external = n_bytes > EXTERNAL_DATA_BYTES
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(), example, str(path),
            dynamo=True,
            opset_version=opset,
            input_names=[t.name for t in spec.inputs],
            output_names=[t.name for t in spec.outputs],
            dynamic_shapes=_nest_varargs(module, _dynamic_shapes(spec)),
            external_data=external,
            verbose=False,
            report=False,
        )
    _strip_metadata(path)
    files = [path]
    data = path.with_name(path.name + ".data")
    if data.exists():
        files.append(data)
    log.info("exported %s (%.1f MB of weights%s)", path.name, n_bytes / 1e6,
             ", external data" if external else "")
    return files
