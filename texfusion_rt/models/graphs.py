"""One descriptor per exported graph: names, dtypes and symbolic shapes.

The exporter (``export/``) writes graphs with exactly these input/output names and dynamic axes,
and copies the descriptors into ``manifest.json``; the runtime checks each ONNX session against
the manifest when it loads a model folder. Nothing here imports onnxruntime or torch.

Symbolic dimension names (strings) are dynamic axes; integers are fixed. ``"D"`` is the text
embedding width of the model (1024 for SD2), recorded in the manifest's ``text.hidden_size``.

===================  =================================================================
graph                signature (channel-first, float32 unless said)
===================  =================================================================
``text_encoder``     input_ids (batch, 77) int64 -> last_hidden_state (batch, 77, D)
``unet``             sample (batch, 5, height, width) [4 latent channels + depth LAST],
                     timestep (batch,) int64, encoder_hidden_states (batch, 77, D)
                     -> noise_pred (batch, 4, height, width)   [epsilon prediction]
``vae_encoder``      image (batch, 3, H, W) in [-1, 1]
                     -> latent_mean, latent_logvar (batch, 4, H/8, W/8)  [unscaled latents;
                     logvar already clamped to [-30, 20] as diffusers' DiagonalGaussian does]
``vae_decoder``      latent (batch, 4, height, width)  [unscaled: z / scaling_factor]
                     -> image (batch, 3, 8*height, 8*width), nominally in [-1, 1], not clamped
===================  =================================================================
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: ``name``, ONNX element type name (``"float32"``, ``"int64"``,
    ``"float16"``) and shape, each dimension an int (fixed) or a str (named dynamic axis)."""

    name: str
    dtype: str
    shape: tuple

    def to_json(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class GraphSpec:
    """A graph's role name, default file name and its inputs/outputs."""

    name: str
    file: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


def sd2_depth_graphs(hidden_size: int, text_length: int = 77, latent_channels: int = 4,
                     depth_channels: int = 1, float_dtype: str = "float32") -> dict[str, GraphSpec]:
    """Descriptors of the four SD2-depth graphs.

    ``hidden_size`` is D, the text embedding width (= the UNet's cross-attention dim).
    ``float_dtype`` is the element type of float inputs/outputs (``"float16"`` for --fp16 exports).
    Returns ``{role: GraphSpec}`` for roles ``text_encoder``, ``unet``, ``vae_encoder``,
    ``vae_decoder``.
    """
    f = float_dtype
    c = latent_channels
    return {
        "text_encoder": GraphSpec(
            "text_encoder", "text_encoder.onnx",
            (TensorSpec("input_ids", "int64", ("batch", text_length)),),
            (TensorSpec("last_hidden_state", f, ("batch", text_length, hidden_size)),),
        ),
        "unet": GraphSpec(
            "unet", "unet.onnx",
            (
                TensorSpec("sample", f, ("batch", c + depth_channels, "height", "width")),
                TensorSpec("timestep", "int64", ("batch",)),
                TensorSpec("encoder_hidden_states", f, ("batch", text_length, hidden_size)),
            ),
            (TensorSpec("noise_pred", f, ("batch", c, "height", "width")),),
        ),
        "vae_encoder": GraphSpec(
            "vae_encoder", "vae_encoder.onnx",
            (TensorSpec("image", f, ("batch", 3, "image_height", "image_width")),),
            (
                TensorSpec("latent_mean", f, ("batch", c, "height", "width")),
                TensorSpec("latent_logvar", f, ("batch", c, "height", "width")),
            ),
        ),
        "vae_decoder": GraphSpec(
            "vae_decoder", "vae_decoder.onnx",
            (TensorSpec("latent", f, ("batch", c, "height", "width")),),
            (TensorSpec("image", f, ("batch", 3, "image_height", "image_width")),),
        ),
    }


def controlnet_residuals(block_out_channels: list[int], layers_per_block: int) -> list[tuple[str, int, int]]:
    """The residuals a ControlNet hands the UNet, in diffusers' order: ``[(name, channels,
    level)]`` with ``down_residual_0`` (conv_in), one per resnet layer of each down block and one
    per downsampler, then ``mid_residual``; ``level`` k means spatial size (h / 2**k, w / 2**k)."""
    out = [("down_residual_0", block_out_channels[0], 0)]
    n = len(block_out_channels)
    for lvl, ch in enumerate(block_out_channels):
        for _ in range(layers_per_block):
            out.append((f"down_residual_{len(out)}", ch, lvl))
        if lvl < n - 1:
            out.append((f"down_residual_{len(out)}", ch, lvl + 1))
    out.append(("mid_residual", block_out_channels[-1], n - 1))
    return out


def sd15_controlnet_graphs(hidden_size: int, block_out_channels: list[int], layers_per_block: int,
                           text_length: int = 77, latent_channels: int = 4,
                           float_dtype: str = "float32") -> dict[str, GraphSpec]:
    """Descriptors of the SD1.5 + ControlNet-depth graphs (paper section 4.3).

    ``controlnet``: sample (batch, 4, height, width), timestep (batch,) int64,
    encoder_hidden_states (batch, 77, D), controlnet_cond (batch, 3, image_height, image_width)
    [the depth image in [0, 1], near bright, replicated to 3 channels, at image resolution]
    -> the residuals of :func:`controlnet_residuals` (conditioning scale 1; scale in numpy).
    ``unet``: sample, timestep, encoder_hidden_states and those residuals -> noise_pred.
    ``text_encoder``, ``vae_encoder``, ``vae_decoder`` as for SD2-depth.
    """
    f = float_dtype
    base = sd2_depth_graphs(hidden_size, text_length, latent_channels, 0, float_dtype)
    res = tuple(TensorSpec(name, f, ("batch", ch) + (("height", "width") if lvl == 0 else
                                                    (f"height/{2 ** lvl}", f"width/{2 ** lvl}")))
                for name, ch, lvl in controlnet_residuals(block_out_channels, layers_per_block))
    head = base["unet"].inputs
    base["unet"] = GraphSpec("unet", "unet.onnx", head + res, base["unet"].outputs)
    base["controlnet"] = GraphSpec(
        "controlnet", "controlnet.onnx",
        head + (TensorSpec("controlnet_cond", f, ("batch", 3, "image_height", "image_width")),), res)
    return base


GRAPH_ROLES = ("text_encoder", "unet", "vae_encoder", "vae_decoder")
CONTROLNET_ROLES = ("text_encoder", "unet", "controlnet", "vae_encoder", "vae_decoder")
