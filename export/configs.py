"""Architectures of Stable Diffusion 2 depth: the real one and the tiny one the repository ships.

Each config is a plain dict in diffusers' format (``UNet2DConditionModel``, ``AutoencoderKL``,
``CLIPTextConfig``, scheduler). The real values are those of ``stabilityai/stable-diffusion-2-depth``.
The tiny one keeps every *signature* (5-channel UNet input with depth last, 4 latent channels,
VAE scale factor 8, the real 49408-token CLIP vocabulary, 77 tokens, epsilon prediction, the same
scheduler) and shrinks widths so that the whole folder is a few MB and one UNet call at batch 2,
64x64 latents takes about 10 ms on two CPU cores (measured: see ``bench/bench_models.py``).
Note diffusers' naming: ``attention_head_dim`` in a UNet config is the number of heads.
"""

from __future__ import annotations

import copy

SCHEDULER = {
    # diffusers' scheduler_config of stable-diffusion-2-depth (PNDM in the checkpoint; the runtime
    # reads only the noise schedule and prediction type and runs its own DDIM).
    "num_train_timesteps": 1000,
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "prediction_type": "epsilon",
    "clip_sample": False,
    "set_alpha_to_one": False,
    "steps_offset": 1,
    "timestep_spacing": "leading",
    "trained_betas": None,
}

REAL = {
    "unet": {
        "sample_size": 64,
        "in_channels": 5,
        "out_channels": 4,
        "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D",
                             "DownBlock2D"],
        "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
        "block_out_channels": [320, 640, 1280, 1280],
        "layers_per_block": 2,
        "attention_head_dim": [5, 10, 20, 20],
        "cross_attention_dim": 1024,
        "use_linear_projection": True,
        "norm_num_groups": 32,
        "norm_eps": 1e-5,
        "flip_sin_to_cos": True,
        "freq_shift": 0,
        "act_fn": "silu",
    },
    "vae": {
        "in_channels": 3,
        "out_channels": 3,
        "latent_channels": 4,
        "down_block_types": ["DownEncoderBlock2D"] * 4,
        "up_block_types": ["UpDecoderBlock2D"] * 4,
        "block_out_channels": [128, 256, 512, 512],
        "layers_per_block": 2,
        "norm_num_groups": 32,
        "act_fn": "silu",
        "sample_size": 768,
        "scaling_factor": 0.18215,
    },
    "text_encoder": {
        "vocab_size": 49408,
        "hidden_size": 1024,
        "intermediate_size": 4096,
        "num_hidden_layers": 23,
        "num_attention_heads": 16,
        "max_position_embeddings": 77,
        "hidden_act": "gelu",
        "layer_norm_eps": 1e-5,
        "projection_dim": 512,
        "bos_token_id": 0,
        "eos_token_id": 2,
        "pad_token_id": 1,
    },
    "scheduler": SCHEDULER,
}

TINY = {
    "unet": {
        "sample_size": 64,
        "in_channels": 5,
        "out_channels": 4,
        "down_block_types": ["DownBlock2D", "DownBlock2D", "CrossAttnDownBlock2D"],
        "up_block_types": ["CrossAttnUpBlock2D", "UpBlock2D", "UpBlock2D"],
        "block_out_channels": [8, 16, 32],
        "layers_per_block": 1,
        "attention_head_dim": 2,
        "cross_attention_dim": 16,
        "use_linear_projection": True,
        "norm_num_groups": 4,
        "norm_eps": 1e-5,
        "flip_sin_to_cos": True,
        "freq_shift": 0,
        "act_fn": "silu",
    },
    "vae": {
        "in_channels": 3,
        "out_channels": 3,
        "latent_channels": 4,
        "down_block_types": ["DownEncoderBlock2D"] * 4,
        "up_block_types": ["UpDecoderBlock2D"] * 4,
        "block_out_channels": [4, 8, 8, 8],
        "layers_per_block": 1,
        "norm_num_groups": 4,
        # no self-attention in the VAE mid block: at 64x64 latents it is a 4096x4096 softmax per
        # image, which alone made one tiny decode ~0.7 s on two cores
        "mid_block_add_attention": False,
        "act_fn": "silu",
        "sample_size": 512,
        "scaling_factor": 0.18215,
    },
    "text_encoder": {
        "vocab_size": 49408,
        "hidden_size": 16,
        "intermediate_size": 32,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "max_position_embeddings": 77,
        "hidden_act": "gelu",
        "layer_norm_eps": 1e-5,
        "projection_dim": 16,
        "bos_token_id": 0,
        "eos_token_id": 2,
        "pad_token_id": 1,
    },
    "scheduler": SCHEDULER,
}


# Stable Diffusion 1.5 + ControlNet depth (lllyasviel/sd-controlnet-depth), the paper's section
# 4.3 backbone: a 4-channel UNet that adds the ControlNet's residuals, and the ControlNet, which
# reads the depth image at full image resolution.
_SD15_UNET = {
    "sample_size": 64,
    "in_channels": 4,
    "out_channels": 4,
    "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D",
                         "DownBlock2D"],
    "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    "block_out_channels": [320, 640, 1280, 1280],
    "layers_per_block": 2,
    "attention_head_dim": 8,
    "cross_attention_dim": 768,
    "use_linear_projection": False,
    "norm_num_groups": 32,
    "norm_eps": 1e-5,
    "flip_sin_to_cos": True,
    "freq_shift": 0,
    "act_fn": "silu",
}
_CONTROLNET_KEYS = ("in_channels", "down_block_types", "block_out_channels", "layers_per_block",
                    "attention_head_dim", "cross_attention_dim", "use_linear_projection",
                    "norm_num_groups", "norm_eps", "flip_sin_to_cos", "freq_shift", "act_fn")

SD15_REAL = {
    "unet": _SD15_UNET,
    "controlnet": dict({k: _SD15_UNET[k] for k in _CONTROLNET_KEYS},
                       conditioning_embedding_out_channels=[16, 32, 96, 256]),
    "vae": REAL["vae"],
    "text_encoder": dict(REAL["text_encoder"], hidden_size=768, intermediate_size=3072,
                         num_hidden_layers=12, num_attention_heads=12, hidden_act="quick_gelu",
                         projection_dim=768),
    "scheduler": SCHEDULER,
    "pad_token": "<|endoftext|>",  # CLIP ViT-L's tokenizer pads with the end token (49407)
}
_SD15_TINY_UNET = dict(TINY["unet"], in_channels=4, use_linear_projection=False)
SD15_TINY = {
    "unet": _SD15_TINY_UNET,
    "controlnet": dict({k: _SD15_TINY_UNET[k] for k in _CONTROLNET_KEYS},
                       conditioning_embedding_out_channels=[4, 8, 8, 16]),
    "vae": TINY["vae"],
    "text_encoder": TINY["text_encoder"],
    "scheduler": SCHEDULER,
    "pad_token": "<|endoftext|>",
}

ARCHES = ("sd2-depth", "sd15-controlnet-depth")


def architecture(arch: str, tiny: bool) -> dict:
    """A deep copy of the config for ``arch`` (``"sd2-depth"`` or ``"sd15-controlnet-depth"``)."""
    table = {"sd2-depth": (REAL, TINY), "sd15-controlnet-depth": (SD15_REAL, SD15_TINY)}
    if arch not in table:
        from texfusion_rt.errors import ConfigError

        raise ConfigError(f"--arch {arch!r} is not supported (known: {', '.join(ARCHES)})")
    return copy.deepcopy(table[arch][1 if tiny else 0])
