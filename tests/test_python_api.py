"""The Python API as the README shows it: ``asset.save("out/chair")`` creates the missing folder
(and removes it again when the save fails), and a path whose folder is a file is an OutputError."""

from __future__ import annotations

import re

import pytest

from conftest import FAST, MODEL, REPO, shared_mesh_path


@pytest.fixture(scope="module")
def asset_and_config():
    from texfusion_rt.config import load_config
    from texfusion_rt.models import load_model
    from texfusion_rt.pipeline import texture_mesh

    cfg = load_config(None, [*FAST, "bake.texture_size=32", "output.views=false", "output.preview=false"])
    return texture_mesh(shared_mesh_path("suzanne.ply"), "a toy", load_model(MODEL), config=cfg), cfg


def test_readme_snippet_saves_into_a_folder_that_does_not_exist_yet(tmp_path, monkeypatch, asset_and_config):
    asset, cfg = asset_and_config
    readme = (REPO / "README.md").read_text()
    assert re.search(r'^asset\.save\("out/chair"\)', readme, re.M)  # the line this test runs
    monkeypatch.chdir(tmp_path)
    written = asset.save("out/chair", cfg)
    assert [p.name for p in written][-1] == "chair.json"
    assert (tmp_path / "out" / "chair.glb").is_file() and (tmp_path / "out" / "chair.obj").is_file()
    asset.save(tmp_path / "deeper" / "still" / "chair.glb", cfg)
    assert (tmp_path / "deeper" / "still" / "chair.json").is_file()


def test_a_failed_save_removes_the_folders_it_created(tmp_path, monkeypatch, asset_and_config):
    import texfusion_rt.outputs as outputs

    asset, cfg = asset_and_config

    def disk_full(*args, **kwargs):
        raise outputs.OutputError("cannot write: No space left on device")

    monkeypatch.setattr(outputs, "write_json", disk_full)
    with pytest.raises(outputs.OutputError, match="No space"):
        asset.save(tmp_path / "new" / "sub" / "chair", cfg)
    assert list(tmp_path.iterdir()) == []


def test_a_file_where_a_folder_should_be_is_an_output_error(tmp_path, asset_and_config):
    from texfusion_rt.errors import OutputError

    asset, cfg = asset_and_config
    (tmp_path / "out").write_text("a file")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        asset.save(tmp_path / "out" / "x" / "chair", cfg)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
