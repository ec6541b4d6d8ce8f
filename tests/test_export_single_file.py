"""``export single-file``: an original (LDM / OpenCLIP key layout) SD2-depth checkpoint loads back
to the same weights as the diffusers modules it was written from.

The checkpoint is made here from small random diffusers modules that keep SD2-depth's *layout*
(four UNet levels of two layers with attention on the first three, four VAE levels of two layers
with mid-block attention, an OpenCLIP text tower of 23 (+1 ignored) layers) at tiny widths, by a
config-driven diffusers -> LDM key map written for this test. Needs the ``export`` extra.
"""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("safetensors")

pytestmark = pytest.mark.export

_RESNET = (("norm1", "in_layers.0"), ("conv1", "in_layers.2"), ("norm2", "out_layers.0"),
           ("conv2", "out_layers.3"), ("time_emb_proj", "emb_layers.1"), ("conv_shortcut", "skip_connection"))


def _unet_to_ldm(unet) -> dict:
    cfg = unet.config
    n, per = len(cfg.block_out_channels), cfg.layers_per_block
    prefixes = {"conv_in.": "input_blocks.0.0.", "time_embedding.linear_1.": "time_embed.0.",
                "time_embedding.linear_2.": "time_embed.2.", "conv_norm_out.": "out.0.",
                "conv_out.": "out.2.", "mid_block.resnets.0.": "middle_block.0.",
                "mid_block.attentions.0.": "middle_block.1.", "mid_block.resnets.1.": "middle_block.2."}
    for i in range(n):
        for j in range(per):
            k = 1 + i * (per + 1) + j
            prefixes[f"down_blocks.{i}.resnets.{j}."] = f"input_blocks.{k}.0."
            prefixes[f"down_blocks.{i}.attentions.{j}."] = f"input_blocks.{k}.1."
        if i < n - 1:
            prefixes[f"down_blocks.{i}.downsamplers.0.conv."] = f"input_blocks.{(i + 1) * (per + 1)}.0.op."
        has_attn = "CrossAttn" in cfg.up_block_types[i]
        for j in range(per + 1):
            k = i * (per + 1) + j
            prefixes[f"up_blocks.{i}.resnets.{j}."] = f"output_blocks.{k}.0."
            prefixes[f"up_blocks.{i}.attentions.{j}."] = f"output_blocks.{k}.1."
        if i < n - 1:
            prefixes[f"up_blocks.{i}.upsamplers.0."] = f"output_blocks.{i * (per + 1) + per}.{2 if has_attn else 1}."
    out = {}
    for key, val in unet.state_dict().items():
        pre = max((p for p in prefixes if key.startswith(p)), key=len)
        rest = key[len(pre):]
        if "resnets." in pre:
            for a, b in _RESNET:
                rest = rest.replace(a + ".", b + ".", 1) if rest.startswith(a + ".") else rest
        out["model.diffusion_model." + prefixes[pre] + rest] = val
    return out


def _vae_to_ldm(vae) -> dict:
    n, per = len(vae.config.block_out_channels), vae.config.layers_per_block
    prefixes = {}
    for side in ("encoder", "decoder"):
        prefixes[f"{side}.mid_block.resnets.0."] = f"{side}.mid.block_1."
        prefixes[f"{side}.mid_block.resnets.1."] = f"{side}.mid.block_2."
        prefixes[f"{side}.mid_block.attentions.0."] = f"{side}.mid.attn_1."
        prefixes[f"{side}.conv_norm_out."] = f"{side}.norm_out."
    for i in range(n):
        for j in range(per):
            prefixes[f"encoder.down_blocks.{i}.resnets.{j}."] = f"encoder.down.{i}.block.{j}."
        prefixes[f"encoder.down_blocks.{i}.downsamplers.0."] = f"encoder.down.{i}.downsample."
        for j in range(per + 1):
            prefixes[f"decoder.up_blocks.{i}.resnets.{j}."] = f"decoder.up.{n - 1 - i}.block.{j}."
        prefixes[f"decoder.up_blocks.{i}.upsamplers.0."] = f"decoder.up.{n - 1 - i}.upsample."
    attn = {"group_norm.": "norm.", "to_q.": "q.", "to_k.": "k.", "to_v.": "v.", "to_out.0.": "proj_out."}
    out = {}
    for key, val in vae.state_dict().items():
        hits = [p for p in prefixes if key.startswith(p)]
        if not hits:
            out["first_stage_model." + key] = val
            continue
        pre = max(hits, key=len)
        rest = key[len(pre):].replace("conv_shortcut.", "nin_shortcut.")
        if prefixes[pre].endswith("attn_1."):
            for a, b in attn.items():
                if rest.startswith(a):
                    rest = b + rest[len(a):]
            if rest.endswith("weight") and val.ndim == 2:
                val = val[:, :, None, None]  # LDM's attention uses 1x1 convolutions
        out["first_stage_model." + prefixes[pre] + rest] = val
    return out


def _clip_to_openclip(te) -> dict:
    p = "cond_stage_model.model."
    sd = {"text_model." + k.removeprefix("text_model."): v for k, v in te.state_dict().items()}
    out = {p + "token_embedding.weight": sd["text_model.embeddings.token_embedding.weight"],
           p + "positional_embedding": sd["text_model.embeddings.position_embedding.weight"],
           p + "ln_final.weight": sd["text_model.final_layer_norm.weight"],
           p + "ln_final.bias": sd["text_model.final_layer_norm.bias"]}
    d = te.config.hidden_size
    out[p + "text_projection"] = torch.randn(d, d)
    for i in range(te.config.num_hidden_layers + 1):  # + OpenCLIP's last layer, which SD2 drops
        src = i if i < te.config.num_hidden_layers else 0
        h, r = f"text_model.encoder.layers.{src}.", f"{p}transformer.resblocks.{i}."
        for a, b in (("layer_norm1", "ln_1"), ("layer_norm2", "ln_2"), ("mlp.fc1", "mlp.c_fc"),
                     ("mlp.fc2", "mlp.c_proj"), ("self_attn.out_proj", "attn.out_proj")):
            for w in ("weight", "bias"):
                out[f"{r}{b}.{w}"] = sd[f"{h}{a}.{w}"]
        for w in ("weight", "bias"):
            out[f"{r}attn.in_proj_{w}"] = torch.cat([sd[f"{h}self_attn.{q}_proj.{w}"] for q in "qkv"])
    return out


def test_single_file_loads_the_same_weights(tmp_path):
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from safetensors.torch import save_file
    from transformers import CLIPTextConfig, CLIPTextModel

    from texfusion_rt.export import configs
    from texfusion_rt.export.sd2_depth import load_single_file

    real = configs.architecture("sd2-depth", tiny=False)
    torch.manual_seed(0)
    unet = UNet2DConditionModel(**dict(real["unet"], block_out_channels=[32, 32, 64, 64],
                                       attention_head_dim=[2, 2, 4, 4], cross_attention_dim=32,
                                       norm_num_groups=8)).eval()
    vae = AutoencoderKL(**dict(real["vae"], block_out_channels=[8, 8, 16, 16], norm_num_groups=4)).eval()
    te = CLIPTextModel(CLIPTextConfig(**dict(real["text_encoder"], hidden_size=32, intermediate_size=64,
                                             num_attention_heads=2, projection_dim=32))).eval()
    assert te.config.num_hidden_layers == 23

    cfg = tmp_path / "config"
    unet.save_config(cfg / "unet")
    vae.save_config(cfg / "vae")
    te.config.save_pretrained(cfg / "text_encoder")
    (cfg / "scheduler").mkdir()
    (cfg / "scheduler" / "scheduler_config.json").write_text(json.dumps(real["scheduler"]))
    state = {**_unet_to_ldm(unet), **_vae_to_ldm(vae), **_clip_to_openclip(te)}
    state = {k: v.detach().clone().contiguous() for k, v in state.items()}
    save_file(state, str(tmp_path / "512-depth-ema.safetensors"))

    comp = load_single_file(tmp_path / "512-depth-ema.safetensors", cfg)
    for name, a, b in (("unet", unet, comp.unet), ("vae", vae, comp.vae), ("text", te, comp.text_encoder)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys(), name
        bad = [k for k in sa if not torch.equal(sa[k], sb[k].reshape(sa[k].shape))]
        assert not bad, f"{name}: {len(bad)} tensors differ, e.g. {bad[:3]}"
    assert comp.source == {"kind": "single-file", "path": "512-depth-ema.safetensors"}

    # the same checkpoint pickled: refused by default, read with the explicit unsafe flag
    from texfusion_rt.errors import ModelError

    torch.save({"state_dict": state}, tmp_path / "512-depth-ema.ckpt")
    with pytest.raises(ModelError, match="--unsafe-allow-pickle"):
        load_single_file(tmp_path / "512-depth-ema.ckpt", cfg)
    again = load_single_file(tmp_path / "512-depth-ema.ckpt", cfg, allow_pickle=True)
    assert torch.equal(again.unet.conv_in.weight, unet.conv_in.weight)
