"""Tests of the map directory: atomic writes, map.json validation and load errors."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import stdloc
from stdloc.gaussians import FeatureGaussians, save_ply
from stdloc.hashing import file_sha256
from stdloc.mapdir import (
    FORMAT_VERSION,
    GAUSSIANS_PLY,
    MAP_JSON,
    MapFormatError,
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    load_map,
    new_map_meta,
    read_map_json,
    save_map_json,
    update_stage,
    validate_map_meta,
)


def _gaussians(n: int = 5, sh_degree: int = 1, dim: int = 8) -> FeatureGaussians:
    gen = torch.Generator().manual_seed(0)
    k = (sh_degree + 1) ** 2
    return FeatureGaussians(
        means=torch.randn(n, 3, generator=gen), quats=torch.randn(n, 4, generator=gen),
        log_scales=torch.randn(n, 3, generator=gen), opacity_logits=torch.randn(n, generator=gen),
        sh=torch.randn(n, k, 3, generator=gen), features=torch.randn(n, dim, generator=gen))


def _meta(dim: int = 8) -> dict:
    return new_map_meta(extractor_name="alike-t", feature_dim=dim, extractor_stride=1,
                        longest_edge=160, sizes=[(160, 120)],
                        scene_bounds={"min": [0, 0, 0], "max": [1, 1, 1],
                                      "center": [0.5, 0.5, 0.5], "camera_extent": 1.2})


def _write_map(map_dir: Path, g: FeatureGaussians | None = None, **stage_overrides) -> Path:
    """A valid map directory (PLY + map.json with a complete gaussians stage)."""
    g = _gaussians() if g is None else g
    ply = save_ply(g, map_dir / GAUSSIANS_PLY)
    meta = _meta(g.feature_dim)
    meta["stages"]["gaussians"] = {
        "status": "complete", "file": GAUSSIANS_PLY, "num_gaussians": len(g),
        "sh_degree": g.sh_degree, "feature_dim": g.feature_dim, "sha256": file_sha256(ply),
        "config": {}, "metrics": {}, **stage_overrides}
    save_map_json(map_dir, meta)
    return map_dir


def _edit_json(map_dir: Path, edit) -> None:
    path = map_dir / MAP_JSON
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


# -- atomic writes ----------------------------------------------------------------------------


def test_atomic_writes_round_trip(tmp_path: Path) -> None:
    assert atomic_write_bytes(tmp_path / "a" / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert atomic_write_text(tmp_path / "t.txt", "héllo").read_text(encoding="utf-8") == "héllo"
    atomic_write_json(tmp_path / "j.json", {"x": [1, 2]})
    assert json.loads((tmp_path / "j.json").read_text()) == {"x": [1, 2]}
    # the one JSON policy (stdloc.jsonio): strict JSON, non-finite values as null
    atomic_write_json(tmp_path / "nan.json", {"x": float("nan"), "y": (np.float32(2.5),)})
    assert json.loads((tmp_path / "nan.json").read_text()) == {"x": None, "y": [2.5]}
    assert "NaN" not in (tmp_path / "nan.json").read_text()


def test_failed_atomic_write_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    path = atomic_write_text(tmp_path / "f.txt", "old")

    def explode(f) -> None:
        f.write(b"partial new content")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        atomic_write(path, explode)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


# -- map.json -----------------------------------------------------------------------------------


def test_new_meta_is_valid_and_self_describing(tmp_path: Path) -> None:
    meta = _meta()
    validate_map_meta(meta)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["library_version"] == stdloc.__version__
    assert meta["camera_convention"] == "opencv_w2c"
    save_map_json(tmp_path, meta)
    assert read_map_json(tmp_path) == meta


def test_load_map_returns_the_gaussians(tmp_path: Path) -> None:
    g = _gaussians()
    m = load_map(_write_map(tmp_path, g), verify_checksum=True)
    assert torch.equal(m.gaussians.features, g.features)
    assert m.feature_dim == 8 and m.extractor_name == "alike-t"
    assert m.stage("gaussians")["num_gaussians"] == 5 and m.stage("landmarks") is None
    assert load_map(tmp_path, load_gaussians=False).gaussians is None


def test_update_stage_adds_a_stage(tmp_path: Path) -> None:
    _write_map(tmp_path)
    update_stage(tmp_path, "landmarks", {"status": "complete", "file": "landmarks.npz"})
    meta = read_map_json(tmp_path)
    assert set(meta["stages"]) == {"gaussians", "landmarks"}


def test_missing_map_json(tmp_path: Path) -> None:
    save_ply(_gaussians(), tmp_path / GAUSSIANS_PLY)  # a PLY alone is not a map
    with pytest.raises(MapFormatError, match="map.json: not found.*not a complete"):
        load_map(tmp_path)


def test_invalid_json(tmp_path: Path) -> None:
    (tmp_path / MAP_JSON).write_text("{not json")
    with pytest.raises(MapFormatError, match="map.json: not valid JSON"):
        load_map(tmp_path)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.update(format_version=2),
         r"'format_version': expected 1, got 2 \(written by a newer stdloc"),
        (lambda m: m.update(format="other"), r"field 'format': expected 'stdloc-map'"),
        (lambda m: m.pop("library_version"), r"missing field 'library_version'"),
        (lambda m: m.update(camera_convention="opengl_c2w"),
         r"field 'camera_convention': expected 'opencv_w2c', got 'opengl_c2w'"),
        (lambda m: m["feature_extractor"].update(dim="64"),
         r"field 'feature_extractor.dim': expected an int > 0, got '64'"),
        (lambda m: m["scene_bounds"].update(min=[0, 0]),
         r"field 'scene_bounds.min': expected 3 finite numbers"),
        (lambda m: m["stages"].pop("gaussians"), r"missing field 'stages.gaussians'"),
        (lambda m: m["stages"]["gaussians"].update(status="running"),
         r"'stages.gaussians.status': expected 'complete', got 'running'"),
        (lambda m: m["stages"]["gaussians"].update(feature_dim=16),
         r"'stages.gaussians.feature_dim': expected feature_extractor.dim = 8, got 16"),
    ],
)
def test_bad_map_json_fields_are_named(tmp_path: Path, edit, message: str) -> None:
    _write_map(tmp_path)
    _edit_json(tmp_path, edit)
    with pytest.raises(MapFormatError, match=message) as info:
        load_map(tmp_path)
    assert str(tmp_path / MAP_JSON) in str(info.value)


def test_feature_dim_mismatch_between_ply_and_map_json(tmp_path: Path) -> None:
    _write_map(tmp_path)
    save_ply(_gaussians(dim=16), tmp_path / GAUSSIANS_PLY)  # replaced behind map.json's back
    with pytest.raises(MapFormatError, match=r"gaussians.ply: feature dimension \(feat_\* "
                       r"properties\) is 16, but field 'feature_extractor.dim'.*expects 8"):
        load_map(tmp_path)


def test_count_and_sh_mismatch_and_checksum(tmp_path: Path) -> None:
    _write_map(tmp_path)
    save_ply(_gaussians(n=4), tmp_path / GAUSSIANS_PLY)
    with pytest.raises(MapFormatError, match="Gaussian count is 4, but field "
                       "'stages.gaussians.num_gaussians'.*expects 5"):
        load_map(tmp_path)
    with pytest.raises(MapFormatError, match="SHA-256 differs"):
        load_map(tmp_path, verify_checksum=True)
    save_ply(_gaussians(sh_degree=2), tmp_path / GAUSSIANS_PLY)
    with pytest.raises(MapFormatError, match=r"SH degree .* is 2, but field "
                       r"'stages.gaussians.sh_degree'.*expects 1"):
        load_map(tmp_path)


def test_missing_ply(tmp_path: Path) -> None:
    _write_map(tmp_path)
    os.remove(tmp_path / GAUSSIANS_PLY)
    with pytest.raises(MapFormatError, match="gaussians.ply: missing"):
        load_map(tmp_path)


def test_save_map_json_refuses_invalid_meta(tmp_path: Path) -> None:
    meta = _meta()
    meta["feature_extractor"]["stride"] = 0
    with pytest.raises(MapFormatError, match="'feature_extractor.stride': expected an int >= 1"):
        save_map_json(tmp_path, meta)
    assert not (tmp_path / MAP_JSON).exists()
