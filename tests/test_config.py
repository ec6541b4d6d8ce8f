"""Run configuration: defaults follow the paper, TOML loading, --set overrides, clear errors."""

from __future__ import annotations

import pytest

from texfusion_rt.config import TextureConfig, load_config, parse_value
from texfusion_rt.errors import ConfigError


def test_defaults_follow_the_paper():
    c = TextureConfig()
    assert c.rounds.steps == 50 and (c.rounds.t_min, c.rounds.t_max) == (300, 1000)
    assert c.rounds.eta == 1.0 and c.rounds.tau1 == 0.5 and c.rounds.tau2 == 0.0
    assert c.rounds.round2_t == 500 and c.rounds.resolution is None  # None: the model's sample_size
    assert c.rounds.latent_resolution == 64 and c.rounds.sampler == "sims"
    assert c.guidance.w_joint == 5.0 and c.guidance.w_text == 3.0
    assert c.colorfield.lr == 0.01 and c.colorfield.iterations == 100
    assert c.bake.texture_size == 1024


def test_toml_then_overrides(tmp_path):
    p = tmp_path / "run.toml"
    p.write_text('[rounds]\nsteps = 30\npreset = "human"\n[bake]\ntexture_size = 2048\n[output]\nformats = ["glb"]\n')
    c = load_config(p, ["rounds.steps=12", "guidance.negative_prompt=\"blurry, dark\""])
    assert c.rounds.steps == 12 and c.rounds.preset == "human"
    assert c.bake.texture_size == 2048 and c.output.formats == ("glb",)
    assert c.guidance.negative_prompt == "blurry, dark"
    d = c.to_dict()
    assert d["rounds"]["steps"] == 12


def test_parse_value():
    assert parse_value("3") == 3 and parse_value("0.5") == 0.5 and parse_value("true") is True
    assert parse_value("[1, 2]") == [1, 2] and parse_value("hello") == "hello"


@pytest.mark.parametrize(
    "item,needle",
    [
        ("rounds.stepz=3", "unknown setting rounds.stepz"),
        ("rounds.steps=many", "expected an integer"),
        ("guidance.mode=loud", "expected one of"),
        ("steps=3", "section.key=value"),
        ("nothing", "section.key=value"),
        ("colorfield.lr=-1", "lr"),
        ("output.formats=fbx", "expected one of"),
        ("rounds.sampler=parallel", "expected one of"),
        ("rounds.resolution=big", "expected an integer"),
    ],
)
def test_bad_overrides(item, needle):
    with pytest.raises(ConfigError) as exc:
        load_config(None, [item])
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_bad_toml_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[rounds\nsteps = 3\n")
    with pytest.raises(ConfigError, match="bad.toml: invalid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_latent_resolution_and_sampler_settings():
    c = load_config(None, ["rounds.resolution=32", "rounds.sampler=independent"])
    assert c.rounds.resolution == 32 and c.rounds.sampler == "independent"
    assert c.rounds.with_default_resolution(16).resolution == 32  # an explicit value wins
    d = TextureConfig().rounds
    assert d.with_default_resolution(16).resolution == 16 and d.resolution is None
    assert load_config(None, ["rounds.resolution=none"]).rounds.resolution is None
