"""What ``export toy`` trains, without torch: the toy architecture, the recipe (its defaults and
the measurements beside them) and the check of an ``--init`` folder against it.

The command line builds and checks a recipe from its options here before it loads torch, so that a
bad option is refused at once (and named even where the export extra is missing);
:mod:`texfusion_rt.export.toy` trains it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import configs

# The toy architecture: SD2-depth's signatures (5-channel UNet with depth last, 4 latent
# channels, VAE scale factor 8, the real CLIP vocabulary and 77 tokens, SD2's scheduler) at widths
# a 2-core CPU trains in minutes. GroupNorm with ONE group everywhere: at 4-8 channels per block,
# one channel per group normalizes each image's mean colour away (a VAE that reconstructs grey).
TOY = {
    "unet": dict(configs.TINY["unet"], sample_size=16, block_out_channels=[32, 48, 64],
                 down_block_types=["DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"],
                 up_block_types=["CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"],
                 attention_head_dim=4, norm_num_groups=1),
    "vae": dict(configs.TINY["vae"], block_out_channels=[16, 32, 32, 32], norm_num_groups=1,
                sample_size=128),
    "text_encoder": configs.TINY["text_encoder"],
    "scheduler": configs.SCHEDULER,
}


@dataclass
class ToyRecipe:
    """What ``export toy`` trains: data, step counts and optimiser settings (all recorded in the
    manifest). ``minutes`` caps the wall time of the two training phases (None: no cap); a phase
    cut short by it says so in the manifest. The SIMS figures measured beside the fields (and in
    :mod:`~texfusion_rt.export.toy`'s docstrings) predate the colour field's silhouette margin,
    the bundled model's among them (models/README.md gives its figures with the margin)."""

    seed: int = 0
    # Measured: twice the shapes at half the views each (--meshes 1280 --views-per-mesh 6, the
    # same 7680 pictures; seed 0, --minutes 42, all 4800 UNet steps, VAE 22.32 dB, eps MSE 0.0371)
    # split suzanne's single views better (0.84/0.89, 0.81/0.93) but not its texture: SIMS at 20
    # steps two-tone 0.90/0.75, 0.97/0.83 | 0.77/0.53, 0.69/0.93 on bunny | suzanne, named colours
    # 4/8 | 5/8 (chroma 56), gate 15 and 16 of 16 clean. On the 32x32 pair-rows model (beside
    # unet_caption_mix), trained on the same way for 42 minutes (seed 3, its command otherwise;
    # 2550 s, data 541 s, the UNet cut at 1128 steps, eps MSE 0.0209): SIMS at 20 steps 0.98/0.91,
    # 1.00/0.83 | 0.75/1.00, 0.87/0.98, so suzanne yellow/purple fell back under the bar;
    # independent 0.94/0.94, 0.97/0.92 | 0.74/1.00, 0.86/0.95. Not kept
    meshes: int = 640
    views_per_mesh: int = 12
    # pictures' side in pixels; the latents (and the runtime's default latent resolution) are an
    # eighth of it
    image_size: int = 128
    vae_steps: int = 1200
    vae_batch: int = 16
    vae_crop: int = 64
    vae_lr: float = 1e-3  # peak, after a linear warm-up over vae_warmup steps
    vae_warmup: int = 0
    vae_decay: str = "constant"  # or "cosine" (to 0 at vae_steps)
    vae_kl: float = 1e-6
    # plane-split pictures (VAE only, :func:`split_pictures`): meshes x views, their share of each
    # VAE batch, and the exponent of the region-balanced loss (:func:`region_weights`; 0: plain L2).
    # Off in the bundled model's recipe; PLANE_SPLIT_VAE turns them on
    split_meshes: int = 0
    split_views: int = 6
    vae_split_share: float = 0.5
    vae_balance: float = 0.0
    # channels of the VAE's four blocks (TOY["vae"]'s 16,32,32,32 by default); its 4 latent
    # channels and scale factor 8 are SD2's and stay. Measured: `export toy OUT --seed 0
    # --vae-recipe plane-split --vae-widths 24,48,48,48 --unet-steps 1` (933 s in all, part of it
    # beside a test run; the 2400 VAE steps about 10 minutes): 28.05 dB on the first
    # 512 toy pictures (the default widths' plane-split VAE 26.20 and 25.71 dB in two runs),
    # scaling factor 0.7342. The exact split's round trip, baked (bench_toy.py
    # --two-tone-ceiling): at 16x16 latents bunny red C83 over blue C104 (0.95/1.00), yellow C81
    # over purple C76 (0.99/1.00), suzanne red C84 over purple C73 (0.97/0.92), yellow C84 over
    # pink C24 (1.00/0.66): suzanne's lower sliver is still lost (default widths: red over purple,
    # 0.92; yellow over pink, 0.45 and 0.63). At 32x32 latents (--set rounds.resolution=32, views
    # of 256 pixels) all four keep their halves: bunny red C84 over blue C112 (0.98/1.00), yellow
    # C80 over purple C86 (0.99/1.00); suzanne red C84 over blue C102 (0.98/0.99), yellow C84 over
    # purple C60 (1.00/0.94), the first VAE measured whose round trip clears the two-tone bar on
    # both meshes (the default widths at 32x32: suzanne's purple 0.81, pink). A UNet at 32x32
    # latents costs about 2.8x a step at 16x16 (batch 48, forward, backward and AdamW: 0.58 s
    # against 0.21 s on this machine)
    vae_widths: tuple = tuple(TOY["vae"]["block_out_channels"])
    # channels of the UNet's three levels (16x16, 8x8, 4x4 latents), TOY["unet"]'s by default.
    # Measured: a wider lowest level, (32, 48, 96) (2.38 M parameters against 1.37 M, 8 % more
    # time per step; seed 0, --minutes 42 on the bundled recipe's cached VAE, all 4800 steps in
    # 1890 s, eps MSE 0.0389), gave the views more room to place a two-tone split from the whole
    # shape and did not use it: SIMS at 20 steps two-tone 0.86/0.93, 0.96/0.78 | 0.42/0.99,
    # 0.84/0.46 on bunny | suzanne (bundled 0.91/0.93, 0.96/0.85 | 0.52/0.98, 0.73/0.86), the
    # views' majority on suzanne 0.55/0.90, 0.84/0.57; held-out single views 0.77/0.91, 0.94/0.41
    # (split follows height 0.20 and 0.11); named colours 8/8 | 8/8, gate 16/16 with 5 classes on
    # both. Its folder is 16 MB, over the bundle's 12. Not kept
    unet_widths: tuple = tuple(TOY["unet"]["block_out_channels"])
    # attention heads of every UNet transformer (diffusers' ``attention_head_dim``, which sets the
    # number of heads; TOY["unet"]'s 4 by default: heads of 12 and 16 channels at the 8x8 and 4x4
    # levels). Each width must divide by it. Why try more: with the token-identity loss one head of
    # four bound a pair's colours to its halves, weakly (bench_toy.py --cross-attention). Measured:
    # 8 heads with --text-identity 0.1 (seed 0, the bundled recipe's cached VAE, 22.67 dB; no
    # --minutes, all 4800 UNet steps in 5292 s on a slow machine, 20 % more time per step, eps MSE
    # 0.0392) bound less, not more (the best head +0.17 against +0.56 with 4 heads; one 4x4 head
    # takes Y, 0.48 above and 0.54 below, from both halves alike) and read pairs no better:
    # --two-tone-reading at level 950 first colour 0.69, second 0.17, both 0.10, the lower half in
    # the first colour 0.44, named 0.96 (4 heads with the same loss: 0.69, 0.18, 0.12, 0.43, 0.97);
    # SIMS at 20 steps named 7/8 | 7/8, two-tone 0.92/0.93 pink over cyan, 0.98/0.55 cyan over
    # cyan | 0.57/0.95 pink over cyan, 0.85/0.38 cyan over cyan on bunny | suzanne. Not kept
    unet_heads: int = TOY["unet"]["attention_head_dim"]
    unet_steps: int = 4800
    unet_batch: int = 48
    unet_lr: float = 1e-3
    warmup: int = 200
    ema: float = 0.999
    min_snr: float = 5.0
    x0_weight_cap: float = 10.0
    # extra epsilon-loss weight on the latent pixels along a two-tone picture's split
    # (:func:`boundary_weights`): 0 is the plain loss; the band reaches boundary_band latent
    # pixels either side of the blocks the split runs through
    boundary_weight: float = 0.0
    boundary_band: int = 1
    drop_both: float = 0.10
    drop_text: float = 0.05
    drop_depth: float = 0.05
    caption_mix: dict = field(default_factory=lambda: {"named": 0.35, "two_tone": 0.25, "free": 0.40})
    # share of each caption kind in UNet batches (pictures are drawn with these weights;
    # ``export toy --unet-caption-mix``): the
    # colour-free mode needs the most (its colour comes from the noise alone). Measured: more
    # two-tone (pictures 0.30/0.30/0.40, UNet rows 0.2/0.3/0.5, seed 0, --minutes 42, 4117 UNet
    # steps) did not sharpen the split: SIMS at 20 steps gave named colours 6/8 | 7/8 and two-tone
    # 0.94/0.82, 0.17/0.97 | 0.81/0.67, 0.27/0.98 on bunny | suzanne (the defaults' model: 8/8,
    # 0.91/0.93, 0.95/0.85 | 8/8, 0.53/0.98, 0.73/0.86): which colour takes the middle changes
    # from one training run to the next. On the tapered 32x32 model (``tapered_share`` below),
    # trained on with pair rows at 0.6 (`export toy OUT --seed 2 --init <that model> --vae-recipe
    # plane-split --vae-widths 24,48,48,48 --image-size 256 --cameras rounds --stalked-share 0.15
    # --tapered-share 0.4 --pairs red/blue,yellow/purple --unet-caption-mix
    # named=0.2,two_tone=0.6,free=0.2 --unet-steps 2400 --minutes 42`: 2543 s, data 482 s, the
    # UNet cut at 1278 steps, eps MSE 0.0206), bunny's front views split less low (8 seeds,
    # bench_toy.py --two-tone-seeds: the lower half in the lower colour 0.87, 0.85, 0.94 at
    # azimuths 0, 45, 315 for red/blue, before 0.76, 0.77, 0.84; views over 0.9 on both halves
    # 35 and 37 of 64 on bunny, before 28 and 31; suzanne 15 and 38, before 21 and 43). SIMS at
    # 20 steps 0.99/0.92, 1.00/0.81 | 0.77/0.99, 0.91/0.95 on bunny | suzanne: two of the four
    # cases over the bar, each half in its own colour; `independent` 0.92/0.96, 0.97/0.93 |
    # 0.76/0.99, 0.87/0.96; at 10 steps 0.99/0.92, 1.00/0.83 | 0.79/0.99, 0.89/0.95, at 50
    # 0.99/0.87, 1.00/0.69 | 0.77/0.99, 0.87/0.93. Gate 16 | 16 of 16 clean, 5 | 6 classes; named
    # 8/8 | 8/8; "an object" over 8 seeds 2 | 3 classes. Bunny yellow/purple stays at 0.81 under
    # SIMS where its views improved and `independent` clears it. Not kept: 13 MB, over the
    # bundle's 12, and short on two cases. Trained on again from that model's twice-the-shapes
    # run (beside ``meshes``) with pair rows at 0.8 (named=0.1,two_tone=0.8,free=0.1, seed 4,
    # 2562 s, the UNet cut at 1152 steps, eps MSE 0.0221): SIMS at 20 steps 0.99/0.88, 1.00/0.83 |
    # 0.74/1.00, 0.92/0.95 with a pink lower half, none of the four cases; independent 0.97/0.95,
    # 0.99/0.91 | 0.73/1.00, 0.88/0.96. Suzanne red/blue's band stays at +0.08 (TwoTone.cut). Not
    # kept
    unet_caption_mix: dict = field(default_factory=lambda: {"named": 0.3, "two_tone": 0.2, "free": 0.5})
    # the ordered colour pairs of the two-tone captions (``export toy --pairs``): None is all 56 of
    # the 8 named colours (about 34 pictures each at the default data size); a shorter list puts
    # the same two-tone pictures on fewer captions. Measured (8 pairs, each colour once first and
    # once second, about 240 pictures each; --init models/toy-sd2-depth --unet-steps 1000
    # --text-identity 0.1, seed 0, UNet 1228 s, eps MSE 0.0400): the shares rise, SIMS at 20 steps
    # 0.97/0.93, 0.97/0.73 | 0.63/0.95, 0.71/0.88 on bunny | suzanne (the same run on all 56 pairs:
    # 0.86/0.98, 0.75/0.96 | 0.55/0.97, 0.58/0.96), named 6/8 | 7/8, and the halves stay pink over
    # cyan and cyan over cyan: what the VAE's round trip makes of the exact split (models/README.md).
    # From scratch on the plane-split VAE's latents with the same 8 pairs (--init on a folder of
    # that VAE and a 1-step UNet; all 4800 UNet steps in 3667 s, eps MSE 0.0371) the halves of
    # bunny red/blue are red over blue, and the lower colour climbs on all four: SIMS at 20 steps
    # 0.68/1.00, 0.63/1.00 | 0.43/0.98, 0.37/0.99, named 8/8 | 8/8; trained on from it with
    # --cameras rounds (2237 steps) 0.77/1.00, 0.73/1.00 | 0.55/0.97, 0.44/0.99, and on again with
    # --boundary-weight 2 (1812 steps) 0.80/1.00, 0.74/1.00 | 0.58/0.97, 0.44/0.99. Not kept.
    # At 32x32 latents (the model of ``vae_from`` below) trained on with the two tested pairs
    # alone (--init on it, --pairs red/blue,yellow/purple, --unet-caption-mix
    # named=0.25,two_tone=0.35,free=0.4, --minutes 45: 1217 UNet steps, 1276 s, eps MSE 0.0247) the
    # halves are their own colours on all four cases: SIMS at 20 steps 0.98/0.93 red over blue,
    # 1.00/0.83 yellow over purple | 0.72/0.99 red over blue, 0.87/0.97 yellow over purple; named
    # 8/8 | 8/8, gate 15 | 15 of 16 clean. Bunny red/blue clears the bar; suzanne's split still
    # sits high at 10 and 50 steps and under `independent` alike (models/README.md). Not kept
    pairs: tuple | None = None
    # learning rate of the text encoder, trained with the UNet from its random initialisation.
    # Measured: at 1e-3 (seed 0, --minutes 42 on a slower machine, which cut the VAE at 1087 steps,
    # 22.59 dB, and the UNet at 2949, eps MSE 0.0409) the two-tone pairs stay as unbound as with
    # the default, the halves the same colours (TwoTone.halves): SIMS at 20 steps 0.85/0.96 pink
    # over cyan, 0.92/0.91 cyan over cyan | 0.53/0.97, 0.72/0.95, cyan over cyan both, on bunny |
    # suzanne (the default's model: 0.91/0.94 pink/cyan, 0.96/0.87 cyan/cyan | 0.52/0.98
    # pink/cyan, 0.72/0.75 cyan/cyan). Its text encoder tells the second colour of a pair apart
    # less, not more: the mean cosine between the second colour token's states (averaged over the
    # first colours) is 0.79 (the default's 0.61; the first colour's, 0.23 and 0.21), though the
    # tokens after the pair encode its order more ("a X and Y" against "a Y and X": cosine 0.84,
    # the default's 0.92)
    text_lr: float = 3e-4
    # transformer layers of the text encoder (TOY["text_encoder"]'s by default). A layer at width
    # 16 is about 2,000 parameters beside the token embedding's 790,000, so depth costs the folder
    # almost nothing where width doubles its largest graph. Measured: 4 layers together with more
    # two-tone UNet rows (unet_caption_mix named 0.25, two_tone 0.35, free 0.40; seed 0, no
    # --minutes on a slow machine: all 1200 VAE steps, 22.67 dB, all 4800 UNet steps in 4333 s,
    # eps MSE 0.0394) read a pair as the default does: --two-tone-reading at level 950 first colour
    # 0.74, second 0.23, both 0.17, the lower half in the first colour 0.32, named 0.99 (the
    # bundled model: 0.73, 0.21, 0.14, 0.36, 0.96); the second colour's token states are told
    # apart less (mean cosine 0.83 between two second colours; the bundled model's 0.66 by the
    # same count, the first colour's 0.21 in both). SIMS at 20 steps: named 8/8 | 8/8, two-tone
    # 0.88/0.97 pink over cyan, 1.00/0.62 cyan over cyan | 0.46/0.99 pink over cyan, 0.75/0.69
    # cyan over cyan on bunny | suzanne. Not kept
    text_layers: int = TOY["text_encoder"]["num_hidden_layers"]
    # weight of the token-identity loss (:class:`TokenIdentity`; 0: off): a linear head,
    # trained with the text encoder and not exported, recovers each caption token from the text
    # encoder's state at its position. Why: in the bundled model's text encoder a pair's second
    # colour is linearly decodable from its own token's state for 0.82 of held-out captions (the
    # first colour from its own, 1.00); the states after the first colour are mostly the first
    # colour (bench_toy.py --text-probe). Measured: weight 0.1 (seed 0, the bundled recipe's
    # cached VAE, 22.67 dB; no --minutes on a slow machine, all 4800 UNet steps in 4770 s, eps
    # MSE 0.0390, token identity 0.0005) made the second colour readable from its token (text
    # probe 1.00) and the UNet read it no better: --two-tone-reading at level 950 first colour
    # 0.69, second 0.18, both 0.12, the lower half in the first colour 0.43, named 0.97 (the
    # bundled model: 0.73, 0.21, 0.14, 0.36, 0.96); SIMS at 20 steps named 8/8 | 7/8, two-tone
    # 0.89/0.94, 0.88/0.83 | 0.52/0.97, 0.66/0.84 on bunny | suzanne, the halves pink or cyan over
    # cyan as before. The pair's shortfall is the UNet's, not the text encoder's. Not kept
    text_identity: float = 0.0
    # how the depth maps map inverse depth to [-1, 1] (:data:`texfusion_rt.depth.NORMALIZATIONS`);
    # the manifest's ``depth.normalize`` tells the runtime. "view" is SD2-depth's per-image
    # normalization; "object" fixes the range by the camera distance, so depth is absolute.
    # Measured at 32x32 latents, trained on from the pair-rows model (beside unet_caption_mix)
    # with "object" (seed 5, the rest of its command, 2542 s, the UNet cut at 1104 steps, eps MSE
    # 0.0198): the two-tone band still rises about 0.05 per 10 degrees of camera elevation in
    # single views (bench_toy.py --two-tone-elevations; bunny red/blue -0.05 / +0.01 / +0.05 at
    # 20 / 30 / 40, suzanne +0.01 / +0.06 / +0.10, within 0.01 of that model), and SIMS at 20
    # steps gives 0.99/0.92, 1.00/0.88 | 0.78/0.99, 0.85/0.99; independent 0.97/0.97, 0.99/0.95 |
    # 0.79/1.00, 0.84/0.98. Trained on again from it (seed 6, the UNet cut at 1092 steps, 2196 on
    # absolute depth in all): the same slope (bunny -0.05 / +0.01 / +0.05, suzanne +0.02 / +0.07 /
    # +0.11), SIMS 0.99/0.94, 1.00/0.88 | 0.74/1.00, 0.84/0.99. Neither kept
    depth_normalize: str = "view"
    # where the training cameras sit: "orbit" (:func:`random_camera`), elevation mostly 10-50
    # degrees and any FOV between the tight and the bounding-sphere fit; "rounds"
    # (:func:`round_camera`), the object preset's nine as the rounds place them, so that a view's
    # elevation follows from its label. Measured (seed 0, --minutes 42, all 4800 UNet steps;
    # models/README.md has the whole record): "object" depth alone left the split on the image
    # row (held-out single views 0.75/0.89, 0.97/0.14; SIMS at 20 steps 0.82/0.95, 0.99/0.49 |
    # 0.50/0.98, 0.94/0.32 on bunny | suzanne); with "rounds" cameras the split reads depth more
    # (held-out 0.86/0.92, 0.94/0.73; SIMS 0.92/0.97, 0.96/0.63 | 0.64/0.95, 0.78/0.75) but
    # "an object" came out in 3 colour classes, under the gate's 4; --boundary-weight 2 on top
    # read depth more again and painted no better (SIMS 0.94/0.92, 0.96/0.61 | 0.59/0.96,
    # 0.71/0.80; the same 3 classes); "object" + "rounds" trained about twice as long (9156 UNet
    # steps, 4565 s, over the budget) 0.93/0.97, 0.95/0.86 | 0.66/0.96, 0.73/0.93, the same 3
    # classes. None kept
    cameras: str = "orbit"
    # the largest vertical pan of a training camera, as a share of the picture's half-height
    # (:func:`panned_camera`): every camera moves with its target along its up vector by a
    # uniform share in [-frame_shift, frame_shift] and widens its FOV to keep the object in
    # frame, so that the picture's centre row no longer marks mid-height and only the depth map
    # and the silhouette can tell where the two-tone split runs. 0: the cameras as drawn.
    # Measured on the 32x32 model (`export toy OUT --seed 0 --init <the two-pair 32x32 model, at pairs
    # above> --vae-recipe plane-split --vae-widths 24,48,48,48 --image-size 256 --cameras
    # rounds --frame-shift 0.25 --pairs red/blue,yellow/purple --unet-caption-mix
    # named=0.25,two_tone=0.35,free=0.4 --unet-steps 2400 --minutes 45`: 2737 s, data 433 s, the
    # UNet cut at 1524 steps, eps MSE 0.0201): the split follows world height less, not more
    # (single views, follows height 0.29 and 0.31 on held-out shapes, 0.13 and 0.45 on suzanne,
    # 0.22 and 0.28 on bunny; before: 0.41 and 0.40, 0.28 and 0.31, 0.61 and 0.79), and SIMS at 20
    # steps paints suzanne's split higher: 0.99/0.92, 0.99/0.85 | 0.66/1.00, 0.77/0.99 on bunny |
    # suzanne (before: 0.98/0.93, 1.00/0.83 | 0.72/0.99, 0.87/0.97). At the rounds' cameras the
    # centre row is where mid-height is; taking that cue away did not make the UNet read depth.
    # The same command without --frame-shift (the control: 1370 steps, cut by --minutes, 2741 s)
    # keeps what the pan lost: follows height 0.46 and 0.41 held-out, 0.30 and 0.41 on suzanne,
    # SIMS 0.97/0.94, 1.00/0.86 | 0.72/0.99, 0.84/0.99. So the drop is the pan's, and the extra
    # steps alone do not move suzanne's split either. Not kept
    frame_shift: float = 0.0
    # the share of training shapes that are a body on thin parts or under them (stands, legs,
    # stems, masts: :func:`texfusion_rt.export.toy._stalked`), whose surface lies mostly well above
    # or below mid-height. Why: on the other shapes the area median sits within about 0.1 of the
    # height of mid-height (5-95 % of them: -0.12 to +0.16), so a two-tone split that halves the
    # visible surface is right on average in training, and the 32x32 two-pair model paints a split
    # between mid-height and the area median: on the seen texels a split at the area median would
    # score bunny 1.00/0.74, suzanne 0.72/1.00 (bunny's surface median 0.12 of its height below
    # mid-height, suzanne's 0.12 above; bench_toy.py --two-tone-by-view), and SIMS at 20 steps
    # paints 1.00/0.83 and 0.72/0.99 for yellow/purple and red/blue there. Measured (`export toy
    # OUT --seed 0 --init <the two-pair 32x32 model, at pairs above> --vae-recipe plane-split
    # --vae-widths 24,48,48,48 --image-size 256 --cameras rounds --stalked-share 0.4 --pairs
    # red/blue,yellow/purple --unet-caption-mix named=0.25,two_tone=0.35,free=0.4 --unet-steps 2400
    # --minutes 45`: 2732 s, the UNet cut at 1145 steps, eps MSE 0.0225): SIMS at 20 steps
    # 0.98/0.92, 1.00/0.84 | 0.75/0.99, 0.87/0.99 on bunny | suzanne, against the control's (the
    # same command without the option, frame_shift above) 0.97/0.94, 1.00/0.86 | 0.72/0.99,
    # 0.84/0.99: within run-to-run reach. Single views of held-out stalked shapes split as well
    # before as after (0.97/0.90, 0.98/0.91 on the model it started from; 0.98/0.90, 0.99/0.91
    # after; bench_toy.py --two-tone-views): the split runs along thin rods there, where its place
    # costs the shares, and the loss, little. Not kept. 0: none, and no draw
    stalked_share: float = 0.0
    # the share of training shapes that are an upright body narrowing or widening with height
    # (cones, bells, frustums, pyramids: :func:`texfusion_rt.export.toy._tapered`), whose surface
    # runs across mid-height and lies mostly on the wide end's side. Where stalked shapes move the
    # area median off mid-height with thin parts the split runs along (its place there costs the
    # loss little), these put the split across a wide surface. Measured (`export toy OUT --seed 1
    # --init <the --stalked-share run above> --vae-recipe plane-split --vae-widths 24,48,48,48
    # --image-size 256 --cameras rounds --stalked-share 0.15 --tapered-share 0.4 --pairs
    # red/blue,yellow/purple --unet-caption-mix named=0.25,two_tone=0.35,free=0.4 --unet-steps 2400
    # --minutes 44`: 2667 s, data 578 s, the UNet cut at 1211 steps, eps MSE 0.0226): SIMS at 20
    # steps 0.99/0.88, 1.00/0.80 | 0.79/1.00 red over purple, 0.90/0.98 yellow over purple on bunny
    # | suzanne. Suzanne's yellow/purple clears the bar, the first suzanne case to, but the split
    # came down on both meshes (bunny's lower shares 0.92 -> 0.88 and 0.84 -> 0.80), where a split
    # that read mid-height instead of the surface would rise on bunny: a shift, not that
    # correction, and not told apart from the data's seed (seed 1 alone lowered the bundled
    # recipe's split on every pair). The held-out tapered shapes' single views split well before
    # it (0.95/0.96, 0.96/0.96 on the two-pair model; 0.97/0.97 after). `independent` at 20 steps:
    # 0.94/0.94, 0.97/0.90 | 0.78/0.98, 0.88/0.97: it fuses views that disagree. The model's own
    # single views (8 seeds, bench_toy.py --two-tone-seeds) split bunny low from the front (the
    # lower half 0.71-0.77 in the lower colour at azimuths 0 and 45) and high from the back (the
    # upper half 0.87-0.89 in the upper colour at 180); SIMS makes the views agree, and where they
    # disagree the upper colour wins (bench_toy.py --two-tone-steps; models/README.md). Not kept.
    # 0: none, and no draw
    tapered_share: float = 0.0
    # weight of the attention-binding loss (:func:`attention_binding`): on two-tone rows, each
    # colour token's cross-attention over the picture is pulled onto its own half's surface. A
    # training aid only (the exported graphs keep the default attention); 0 is off. Measured
    # (--init models/toy-sd2-depth --unet-steps 1600 --text-identity 0.1 --attention-binding 0.1,
    # seed 0; 1773 s, eps MSE 0.0392, binding loss 0.52 -> 0.22): the UNet binds (bench_toy.py
    # --cross-attention: every layer has a binding head, +0.18 to +0.70; a 4x4 head takes Y 0.75
    # below, 0.06 above; the bundled model's best head +0.18) and paints pairs worse, the lower
    # colour over the upper half: SIMS at 20 steps named 6/8 | 6/8, two-tone 0.75/0.99, 0.11/0.99
    # | 0.43/0.99, 0.41/0.95 on bunny | suzanne; the same run without the loss (1000 steps)
    # 0.86/0.98, 0.75/0.96 | 0.55/0.97, 0.58/0.96, named 6/8 | 6/8. Not kept
    attention_binding: float = 0.0
    # a toy model folder to start from (its architecture, VAE and scaling factor; the UNet and the
    # text encoder train on from its weights, :func:`~export.sd2_depth.read_folder_weights`); None
    # trains from scratch. Training on from the bundled model (the optimizer restarts, lr 1e-3
    # after warm-up as in its own run) cost it named colours: 6/8 | 6/8 after 1000 steps with
    # --text-identity 0.1 (8/8 | 8/8 before)
    init: str | None = None
    # with ``init``: steps of training the init VAE's decoder on (its encoder, and so the latents
    # its UNet was trained on, unchanged), with the recipe's VAE settings (plane-split pictures,
    # balanced loss, lr schedule); 0 keeps the decoder as it is. Measured on the bundled model
    # (`export toy OUT --init models/toy-sd2-depth --vae-recipe plane-split --vae-decoder-steps
    # 1200 --unet-steps 0 --meshes 160 --seed 0`: 227 s, the decoder 130 s; the text encoder, UNet
    # and VAE encoder re-export to the bundled bytes): PSNR 22.81 -> 23.77 dB; the exact split's
    # round trip (bench_toy.py --two-tone-ceiling) now keeps bunny's halves red C52 over blue C72
    # (bundled: pink over cyan), yellow/purple orange over pink, suzanne red over pink and yellow
    # over yellow. Under SIMS at 20 steps the halves stay what the UNet paints: named 8/8 | 8/8,
    # two-tone 0.92/0.93 pink C30 over cyan C37, 0.98/0.85 cyan over cyan | 0.57/0.98 pink over
    # cyan, 0.90/0.34 (bundled 0.91/0.94, 0.96/0.87 | 0.52/0.98, 0.72/0.75, the same halves). So
    # the pale top over cyan is in the UNet's latents, not in their decoding. Not kept
    vae_decoder_steps: int = 0
    # a toy model folder whose VAE (encoder and decoder) this recipe takes as it is, with the UNet
    # and the text encoder trained from scratch on its latents (the VAE phase is skipped; the
    # scaling factor is measured anew on this recipe's pictures). Its VAE widths must be the
    # recipe's; its picture size may differ: the VAE is convolutional and trains on vae_crop
    # crops, so a VAE trained at 128 pixels serves a recipe at 256 (32x32 latents) without the
    # VAE phase's 10-14 minutes at that size. None: the recipe trains its own VAE (or takes init's).
    # Measured, the first toy model at 32x32 latents: `export toy OUT --seed 0 --vae-recipe
    # plane-split --vae-widths 24,48,48,48 --vae-from FOLDER --image-size 256 --pairs <the 8 pairs>
    # --cameras rounds --minutes 100`, FOLDER the wide plane-split VAE's (28.05 dB at 128 pixels):
    # 5630 s in all (data 561 s, encoding 490 s, all 4800 UNet steps 4499 s at 0.75-1.5 s a step,
    # eps MSE 0.0254), PSNR 29.84 dB on its 256-pixel pictures, scaling factor 0.7943. SIMS at 20
    # steps (the model's 32x32 latents): named 8/8 | 8/8 (fraction 0.99, chroma 79 | 78); two-tone
    # 0.98/0.90 orange C85 over blue C71, 1.00/0.80 yellow C81 over cyan C19 | 0.74/0.99 orange C61
    # over cyan C56, 0.89/0.96 yellow C81 over cyan C25 on bunny | suzanne (the bundled model:
    # 0.91/0.94, 0.96/0.87 | 0.52/0.98, 0.72/0.75, pink or cyan over cyan): the split sits nearer
    # mid-height than any 16x16 model's, the upper red comes out orange and the lower purple cyan;
    # gate 14 | 15 of 16 clean (under the 15 on bunny) with 7 | 6 classes. Its folder is 13 MB,
    # over the bundle's 12. Not kept
    vae_from: str | None = None
    minutes: float | None = None

    @property
    def latent_size(self) -> int:
        return self.image_size // 8


# ``export toy --vae-recipe plane-split``: the VAE recipe that keeps a small region of one colour
# beside a large region of another through the round trip (measured in :func:`train_vae`). Not
# the bundled model's: the UNet trained on its latents split two-tone prompts worse. Its VAE
# phase is about 10 minutes longer than the bundled recipe's (916 s for 2400 steps in a prototype
# run, against 320 s), so ``--unet-steps 3600`` keeps the whole run near 45 minutes on two cores.
PLANE_SPLIT_VAE = {"vae_steps": 2400, "vae_warmup": 50, "vae_decay": "cosine", "split_meshes": 240,
                   "vae_balance": 0.5}


ARCHITECTURE = ("image_size", "unet_widths", "unet_heads", "text_layers", "vae_widths")  # recipe fields an init folder fixes


def _toy_manifest(path: Path) -> dict:
    """The manifest at ``path`` where `export toy` wrote it; ModelError otherwise."""
    from texfusion_rt.errors import ModelError

    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}: cannot read a model manifest ({exc})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("training"), dict) \
            or manifest.get("backbone") != "sd2-depth":
        raise ModelError(f"{path}: not a toy model folder (no training record); --init and --vae-from "
                         "take one that `export toy` wrote")
    return manifest


def recipe_of(manifest: dict) -> dict:
    """The recipe a toy model folder's manifest records, with today's defaults for the fields added
    after it was written (a folder older than a field trained without it, at its default)."""
    return {**asdict(ToyRecipe()), **manifest["training"].get("recipe", {})}


def init_manifest(folder: Path, recipe: ToyRecipe) -> dict:
    """The manifest of the toy model folder ``folder``, checked before any work: ModelError where
    it is not a toy model or its architecture is not the recipe's."""
    from texfusion_rt.errors import ModelError
    from texfusion_rt.models.manifest import MANIFEST_NAME

    path = folder / MANIFEST_NAME
    manifest = _toy_manifest(path)
    theirs = recipe_of(manifest)
    for name in ARCHITECTURE:
        if list(np.atleast_1d(theirs[name])) != list(np.atleast_1d(getattr(recipe, name))):
            raise ModelError(f"{path}: {name} is {theirs[name]}, the recipe's is {getattr(recipe, name)}")
    return manifest


def vae_source_manifest(folder: Path, recipe: ToyRecipe) -> dict:
    """The manifest of the toy model folder ``folder`` whose VAE ``recipe.vae_from`` takes, checked
    before any work: ModelError where it is not a toy model or its VAE widths are not the recipe's
    (its picture size and UNet may differ)."""
    from texfusion_rt.errors import ModelError
    from texfusion_rt.models.manifest import MANIFEST_NAME

    path = folder / MANIFEST_NAME
    manifest = _toy_manifest(path)
    theirs = recipe_of(manifest)
    if list(theirs["vae_widths"]) != list(recipe.vae_widths):
        raise ModelError(f"{path}: vae_widths is {theirs['vae_widths']}, the recipe's is {recipe.vae_widths}")
    return manifest
