"""The command as people type it: axis values that look like options, --version, a top-level
help that says what the tool does, -v/-q on either side of the subcommand, texture --uv,
--threads checked, a flag and a --set for the same key (the later one wins), and flag values
that reach the config exactly as typed."""

from __future__ import annotations

import json

import pytest

from conftest import FAST, MODEL, shared_mesh_path

MESH = "mesh.obj"


def _parse(*argv):
    from texfusion_rt.cli.main import build_parser, join_axis_values

    return build_parser().parse_args(join_axis_values(list(argv)))


def _texture_config(*extra):
    from texfusion_rt.cli.texture_cmd import build_config

    return build_config(_parse("texture", MESH, "-p", "x", "-o", "out", *extra))


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("texfusion-rt: error: "), err
    return err[0]


@pytest.mark.parametrize("form", ["space", "equals"])
def test_negative_axes_with_a_space_or_an_equals_sign(form):
    argv = ["--up", "-z", "--front", "-x"] if form == "space" else ["--up=-z", "--front=-x"]
    cfg = _texture_config(*argv)
    assert (cfg.mesh.up, cfg.mesh.front) == ("-z", "-x")
    args = _parse("inspect", MESH, *argv)
    assert (args.up, args.front) == ("-z", "-x")


def test_inspect_runs_with_up_minus_z(capsys):
    from texfusion_rt.cli.main import main

    mesh = str(shared_mesh_path("suzanne.ply"))
    assert main(["inspect", mesh, "--up", "-z", "--front", "-x", "--json", "--samples", "500"]) == 0
    minus = json.loads(capsys.readouterr().out)
    assert main(["inspect", mesh, "--up=+z", "--front=+x", "--json", "--samples", "500"]) == 0
    plus = json.loads(capsys.readouterr().out)
    assert minus["faces"] == plus["faces"]


def test_an_axis_that_is_not_one_is_one_line_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        _parse("texture", MESH, "-p", "x", "-o", "out", "--up", "up")
    assert exc.value.code == 2 and "--up" in _one_error_line(capsys)


def test_version(capsys):
    from texfusion_rt import __version__
    from texfusion_rt.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"texfusion-rt {__version__}"


def test_top_level_help_describes_the_tool(capsys):
    from texfusion_rt.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "Entry point" not in out
    for words in ("texture", "3D mesh", "text prompt", "TexFusion", "--version", "example:"):
        assert words in out, words


@pytest.mark.parametrize("where", ["before", "after"])
def test_verbose_and_quiet_on_either_side_of_the_subcommand(where):
    for flag, dest in (("-v", "verbose"), ("--verbose", "verbose"), ("-q", "quiet"), ("--quiet", "quiet")):
        for cmd in (["inspect", MESH], ["texture", MESH, "-p", "x", "-o", "out"], ["doctor"], ["model", "verify", "d"],
                    ["preview", MESH, "-o", "p.png"]):
            argv = [flag, *cmd] if where == "before" else [*cmd, flag]
            args = _parse(*argv)
            assert getattr(args, dest) is True, argv
            other = "quiet" if dest == "verbose" else "verbose"
            assert getattr(args, other) is False, argv


def test_quiet_inspect_after_the_subcommand_runs(capsys):
    from texfusion_rt.cli.main import main

    assert main(["inspect", str(shared_mesh_path("suzanne.ply")), "--samples", "500", "-q"]) == 0
    assert "faces" in capsys.readouterr().out


def test_texture_uv_option():
    for mode in ("auto", "keep", "xatlas"):
        assert _texture_config("--uv", mode).mesh.uv == mode
    assert _texture_config().mesh.uv == "auto"


def test_texture_uv_option_reaches_the_run(tmp_path, capsys):
    from texfusion_rt.cli.main import main

    sets = [x for s in [*FAST, "bake.texture_size=32", "output.views=false", "output.preview=false"]
            for x in ("--set", s)]
    mesh = str(shared_mesh_path("suzanne.ply"))  # valid UVs of its own: auto keeps them
    assert main(["texture", mesh, "-p", "x", "-m", str(MODEL), "-o", str(tmp_path / "a"), "-q", "--uv", "xatlas",
                 *sets]) == 0
    assert json.loads((tmp_path / "a.json").read_text())["mesh"]["uv"] == "xatlas"


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5"])
def test_threads_must_be_a_positive_integer(value, capsys):
    with pytest.raises(SystemExit) as exc:
        _parse("texture", MESH, "-p", "x", "-o", "out", "--threads", value)
    assert exc.value.code == 2
    line = _one_error_line(capsys)
    assert "--threads" in line and "positive integer" in line


def test_threads_setting_is_checked_too():
    from texfusion_rt.config import load_config
    from texfusion_rt.errors import ConfigError

    assert _texture_config("--threads", "3").runtime.threads == 3
    with pytest.raises(ConfigError, match="runtime.threads = 0; expected a positive integer"):
        load_config(None, ["runtime.threads=0"])


def test_the_later_of_a_flag_and_a_set_for_the_same_key_wins():
    assert _texture_config("--texture-size", "128", "--set", "bake.texture_size=64").bake.texture_size == 64
    assert _texture_config("--set", "bake.texture_size=64", "--texture-size", "128").bake.texture_size == 128
    assert _texture_config("--up", "+z", "--set", "mesh.up='-y'").mesh.up == "-y"
    assert _texture_config("--set", "mesh.up='-y'", "--up", "-z").mesh.up == "-z"
    assert _texture_config("--steps", "3", "--steps", "4").rounds.steps == 4


def test_config_file_comes_before_flags_and_sets(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text("[bake]\ntexture_size = 256\n[rounds]\nsteps = 7\n")
    cfg = _texture_config("--texture-size", "128", "--config", str(toml))
    assert cfg.bake.texture_size == 128 and cfg.rounds.steps == 7


@pytest.mark.parametrize("text", ['say "no"', "back\\slash", "two\nlines", "-starts with a dash", "'quoted'"])
def test_flag_values_reach_the_config_exactly(text):
    assert _texture_config(f"--negative-prompt={text}").guidance.negative_prompt == text


def test_typed_settings_in_load_config():
    from texfusion_rt.config import load_config
    from texfusion_rt.errors import ConfigError

    cfg = load_config(None, [("bake.texture_size", 96), "rounds.steps=5", ("guidance.negative_prompt", "a\nb")])
    assert cfg.bake.texture_size == 96 and cfg.rounds.steps == 5 and cfg.guidance.negative_prompt == "a\nb"
    with pytest.raises(ConfigError, match="bake.texture_size = '96'; expected an integer"):
        load_config(None, [("bake.texture_size", "96")])


def test_a_subcommand_that_fails_to_import_fails_the_command(monkeypatch):
    """A broken subcommand module is an error, never a command that silently is not there."""
    from texfusion_rt.cli import main as cli_main

    monkeypatch.setitem(cli_main.COMMANDS, "missing", "no_such_cmd")
    with pytest.raises(ModuleNotFoundError, match="no_such_cmd"):
        cli_main.build_parser()


def test_building_the_parser_loads_neither_onnxruntime_nor_torch():
    import subprocess
    import sys

    script = ("import sys; from texfusion_rt.cli.main import build_parser; build_parser(); "
              "print(sorted({m.split('.')[0] for m in sys.modules} & {'onnxruntime', 'torch', 'embreex'}))")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
