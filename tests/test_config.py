"""Run configuration: defaults follow the paper, TOML loading, --set overrides, clear errors."""

from __future__ import annotations

import dataclasses

import pytest

from conftest import modules_loaded_by
from texfusion_rt.config import TextureConfig, load_config, parse_value
from texfusion_rt.errors import ConfigError


def test_defaults_follow_the_paper():
    """The paper's appendix, except the sampler settings its measurements moved beyond it
    (RoundsConfig's docstring and the rounds module doc say why)."""
    c = TextureConfig()
    assert c.rounds.steps == 50 and (c.rounds.t_min, c.rounds.t_max) == (300, 1000)
    assert c.rounds.eta == 1.0 and c.rounds.tau2 == 0.0
    assert c.rounds.tau1 == 1.0 and c.rounds.background == "lead"  # beyond the paper (tau1 0.5)
    assert c.rounds.round2_from == "views" and c.rounds.advance_unvisited is True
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
        # each section checks its own values at load, naming the key
        ("bake.texture_size=5", "bake.texture_size = 5; expected 16..4096"),
        ("bake.pad_texels=-1", "bake.pad_texels = -1; expected >= 0"),
        ("bake.round2_fov_scale=0.1", "bake.round2_fov_scale = 0.1; expected 0.2..1"),
        ("rounds.steps=0", "rounds.steps = 0; expected at least 1"),
        ("rounds.t_min=1000", "rounds.t_min, t_max = 1000, 1000"),
        ("rounds.tau1=2", "rounds.tau1, tau2 in [0, 1]"),
        ("rounds.resolution=12", "rounds.resolution = 12; expected a multiple of 8"),
        ("rounds.lead_steps=-1", "rounds.lead_steps = -1; expected 0 or more"),
        ("output.formats=[]", "output.formats is empty"),
        ("runtime.threads=0", "runtime.threads = 0"),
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


def test_sections_check_themselves_when_built_in_python():
    from texfusion_rt.config import BakeConfig, RoundsConfig

    with pytest.raises(ConfigError, match="bake.texture_size = 8"):
        BakeConfig(texture_size=8)
    with pytest.raises(ConfigError, match="rounds.steps = 0"):
        RoundsConfig(steps=0)


def test_config_imports_with_the_standard_library_alone():
    """Importing config after the package loads nothing outside the standard library."""
    loaded = modules_loaded_by("texfusion_rt.config", after="texfusion_rt")
    assert [m for m in loaded if not m.startswith("texfusion_rt")] == [], loaded


def test_rounds_config_is_the_one_from_config():
    from texfusion_rt import config, rounds

    assert rounds.RoundsConfig is config.RoundsConfig


def test_config_choices_match_the_modules_that_use_them():
    """config names the choices and defaults with the standard library alone; the numpy modules
    that act on them must agree (a drift here would accept a value the sampler cannot run)."""
    import typing

    from texfusion_rt import cameras, colorfield, config, guidance, schedule, sims

    assert cameras.Preset is config.Preset and sims.Renoise is config.Renoise
    assert (schedule.DEFAULT_STEPS, schedule.DEFAULT_T_MIN, schedule.DEFAULT_T_MAX) == (50, 300, 1000)
    assert guidance.GuidanceMode is config.GuidanceMode
    assert set(guidance.PRESET_GUIDANCE) == set(typing.get_args(config.Preset))
    assert colorfield.ColorFieldConfig is config.ColorFieldConfig
