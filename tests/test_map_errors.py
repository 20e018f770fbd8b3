"""A map directory never silently mixes scenes, and its damaged files give one-line errors."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest

from conftest import small_map_config  # noqa: I001
from stdloc.cli import main
from stdloc.data import load_dataset
from stdloc.data.frames import Scene
from stdloc.mapping.checkpoint import load_checkpoint
from stdloc.mapping.gaussians_record import scene_fingerprint
from stdloc.mapping.pipeline import clear_map
from stdloc.mapping.strategy import NoDensification
from stdloc.mapping.train import train_gaussians


@pytest.fixture()
def map_copy(small_map: Path, tmp_path: Path) -> Path:
    out = tmp_path / "map"
    shutil.copytree(small_map, out)
    return out


def test_map_json_records_the_scene_fingerprint(small_map: Path, small_room: Path) -> None:
    meta = json.loads((small_map / "map.json").read_text())
    fp = scene_fingerprint(load_dataset(small_room))
    assert meta["scene"]["sha256"] == fp["sha256"] and meta["scene"]["num_mapping_frames"] == 60
    assert meta["scene"]["preprocess"] == []
    # preprocessing changes the fingerprint: a CLAHE map is another map
    scene = load_dataset(small_room)
    clahe = Scene(scene.root, scene.frames, scene.points, {**scene.info, "preprocess": ["clahe"]})
    assert scene_fingerprint(clahe)["sha256"] != fp["sha256"]


def test_building_into_a_map_of_another_scene_is_refused(map_copy: Path, small_room: Path
                                                         ) -> None:
    meta = json.loads((map_copy / "map.json").read_text())
    meta["scene"]["sha256"] = "0" * 64
    meta["scene"]["root"] = "/data/kitchen"
    (map_copy / "map.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="another scene.*kitchen.*--force"):
        train_gaussians(load_dataset(small_room), map_copy, small_map_config().gaussians)
    clear_map(map_copy)
    assert sorted(p.name for p in map_copy.iterdir()) == []


def test_damaged_map_files_are_one_line_errors(map_copy: Path, queries,
                                               caplog: pytest.LogCaptureFixture) -> None:
    c = queries[0].camera
    args = ["localize", str(map_copy), str(queries[0].image_path), "--intrinsics",
            f"{c.fx},{c.fy},{c.cx},{c.cy}"]
    data = (map_copy / "landmarks.npz").read_bytes()
    (map_copy / "landmarks.npz").write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.ERROR, logger="stdloc"):
        assert main(args) == 2
    assert "landmarks.npz: not a readable .npz file, truncated or corrupt" in caplog.text
    caplog.clear()
    (map_copy / "landmarks.npz").write_bytes(data)
    (map_copy / "detector.pt").unlink()
    with caplog.at_level(logging.ERROR, logger="stdloc"):
        assert main(args) == 2
    assert "detector.pt: not found" in caplog.text


def test_corrupt_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    ckpt = tmp_path / "checkpoints" / "step_0000250.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ValueError, match="corrupt or truncated checkpoint.*delete it"):
        load_checkpoint(ckpt, small_map_config().gaussians, "key", 1.0, "cpu",
                        NoDensification())


def test_map_of_another_version_says_so(map_copy: Path, caplog: pytest.LogCaptureFixture
                                        ) -> None:
    from stdloc.mapdir import load_map

    meta = json.loads((map_copy / "map.json").read_text())
    meta["library_version"] = "0.0.1"
    (map_copy / "map.json").write_text(json.dumps(meta))
    with caplog.at_level(logging.WARNING):
        load_map(map_copy, load_gaussians=False)
    assert "written by stdloc 0.0.1" in caplog.text


def test_queries_get_the_preprocessing_the_map_recorded(map_copy: Path, queries,
                                                        tmp_path: Path) -> None:
    import numpy as np

    from stdloc.data.preprocess import apply_clahe
    from stdloc.localize import Localizer
    from stdloc.localize.localizer import load_image

    meta = json.loads((map_copy / "map.json").read_text())
    meta["scene"]["preprocess"] = ["clahe", "masks"]
    (map_copy / "map.json").write_text(json.dumps(meta))
    loc = Localizer.from_map(map_copy)
    assert loc.preprocess == ("clahe",)  # masks are a mapping-only input
    raw = queries[0].image_path
    as_mapped = load_image(apply_clahe(queries[:1], tmp_path / "clahe")[0].image_path)
    got = loc._preprocess(load_image(raw))
    assert np.abs(got.numpy() - as_mapped.numpy()).max() <= 1.0 / 255 + 1e-6
    assert np.abs(got.numpy() - load_image(raw).numpy()).mean() > 0.01  # it did change


def test_exif_orientation_is_applied_everywhere(tmp_path: Path) -> None:
    """Mapping (read_rgb), localization (load_image) and the CLI's image size agree with
    the service: an EXIF-rotated photo is used as displayed."""
    import numpy as np
    from PIL import Image

    from stdloc.imageio import image_size, read_rgb
    from stdloc.localize.localizer import load_image
    from stdloc.service.inputs import decode_image

    yy, xx = np.mgrid[0:40, 0:60]
    shown = np.stack([xx * 4, yy * 6, 255 - xx * 4], -1).astype(np.uint8)  # 60x40 displayed
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "rotated.jpg"
    Image.fromarray(np.ascontiguousarray(np.rot90(shown, k=1))).save(path, quality=95,
                                                                      exif=exif.tobytes())
    assert image_size(path) == (60, 40)
    assert read_rgb(path).shape == (40, 60, 3)
    assert np.abs(read_rgb(path).astype(float) - shown).mean() < 5
    assert np.allclose(load_image(path).numpy(), read_rgb(path) / 255.0)
    assert np.allclose(decode_image(path.read_bytes(), max_pixels=10**6), read_rgb(path) / 255.0)
    # the SIFT paths (triangulation and the baseline's queries) see the displayed image too
    from stdloc.cameras import Camera
    from stdloc.data.frames import Frame
    from stdloc.mapping.sift import extract_sift
    from stdloc.mapping.triangulate import _check_frames, _point_colors

    texture = np.random.default_rng(0).integers(0, 256, (40, 60), dtype=np.uint8)
    textured = np.repeat(np.kron(texture[::4, ::4], np.ones((4, 4), np.uint8))[..., None], 3, 2)
    sift_path = tmp_path / "sift.png"
    Image.fromarray(np.ascontiguousarray(np.rot90(textured, k=1))).save(
        sift_path, exif=exif.tobytes())
    from_file, from_pixels = extract_sift(sift_path), extract_sift(textured)
    assert len(from_file.xy) > 10
    np.testing.assert_allclose(from_file.xy, from_pixels.xy, atol=1e-3)
    cam = Camera.from_params(50.0, 50.0, 30.0, 20.0, 60, 40)
    frames = [Frame(f"{k}.png", sift_path, cam, "train") for k in range(2)]
    _check_frames(frames)  # 60x40 as displayed: no size error
    xy = np.array([[5.5, 3.5], [50.5, 30.5]])
    colors = _point_colors(frames, 2, np.array([0, 1]), np.array([1, 1]), xy)
    np.testing.assert_allclose(colors, textured[[3, 30], [5, 50]] / 255.0)


def test_only_the_image_module_opens_image_files() -> None:
    """Every reader goes through stdloc.imageio, which applies the EXIF orientation."""
    src = Path(__file__).resolve().parents[1] / "src" / "stdloc"
    offenders = [str(p.relative_to(src)) for p in src.rglob("*.py")
                 if p.name != "imageio.py"
                 and ("Image.open(" in p.read_text() or "exif_transpose" in p.read_text())]
    assert offenders == []


def test_cli_refuses_a_principal_point_outside_the_image(small_map: Path, queries,
                                                         caplog: pytest.LogCaptureFixture
                                                         ) -> None:
    c = queries[0].camera
    with caplog.at_level(logging.ERROR, logger="stdloc"):
        rc = main(["localize", str(small_map), str(queries[0].image_path), "--intrinsics",
                   f"{c.fx},{c.fy},{10 * c.width},{c.cy}"])
    assert rc == 2 and "principal point" in caplog.text and "outside" in caplog.text


def _tree(root: Path) -> dict[str, str]:
    """Every entry below ``root``: file -> SHA-256, folder -> "dir"."""
    import hashlib

    return {str(p.relative_to(root)): ("dir" if p.is_dir()
                                       else hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*"))}


def test_map_and_evaluate_leave_the_dataset_untouched(tiny_synthetic_dataset: Path,
                                                      tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A Blender RGBA dataset mapped with CLAHE (two kinds of derived images) and evaluated:
    the dataset folder's tree and hashes do not change; the derived images live in the user
    cache (here a temporary $XDG_CACHE_HOME)."""
    from stdloc.data import load_dataset
    from stdloc.data.export import export_blender
    from stdloc.mapping.config import get_preset
    from stdloc.mapping.pipeline import MapConfig, build_map
    from stdloc.mapping.sample_landmarks import LandmarkConfig
    from stdloc.mapping.train_detector import DetectorTrainConfig

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    root = tmp_path / "blender"
    export_blender(load_dataset(tiny_synthetic_dataset), root)
    before = _tree(root)
    config = MapConfig(get_preset("cpu-quick", steps=20, checkpoint_every=0),
                       LandmarkConfig(), DetectorTrainConfig(steps=5, batch_size=1,
                                                             hidden=(8, 8, 8)))
    build_map(load_dataset(root, clahe=True), tmp_path / "map", config, progress=False)
    rc = main(["evaluate", str(tmp_path / "map"), str(root), "--output",
               str(tmp_path / "eval"), "--no-progress"])
    assert rc == 0 and (tmp_path / "eval" / "summary.json").is_file()
    assert _tree(root) == before
    derived = list((tmp_path / "xdg" / "stdloc" / "derived").rglob("*.png"))
    assert len(derived) >= 2 * len(load_dataset(root).frames)  # composited and equalised


def test_cli_map_settings_from_set_and_config(tiny_synthetic_dataset: Path, tmp_path: Path,
                                              caplog: pytest.LogCaptureFixture) -> None:
    """``stdloc map --config FILE.toml --set KEY=VALUE``: the bench recipes' [scenes.map]
    keys, checked strictly, applied in order (preset < file < --set < flags) and recorded
    in map.json with the build's time."""
    config = tmp_path / "quick.toml"
    config.write_text('longest_edge = 64\n[gaussians]\nsteps = 40\n[detector]\nenabled = true\n'
                      'steps = 9\nhidden = [8, 8, 8]\n')
    out = tmp_path / "map"
    rc = main(["map", str(tiny_synthetic_dataset), str(out), "--config", str(config),
               "--set", "steps=15", "--set", "checkpoint_every=0", "--set",
               "landmarks.num_anchors=512", "--longest-edge", "72", "--no-progress"])
    assert rc == 0
    meta = json.loads((out / "map.json").read_text())
    gs = meta["stages"]["gaussians"]["config"]
    assert (gs["steps"], gs["checkpoint_every"], gs["longest_edge"]) == (15, 0, 72)
    assert meta["stages"]["detector"]["config"]["steps"] == 9
    assert meta["stages"]["detector"]["config"]["hidden"] == [8, 8, 8]
    assert meta["stages"]["landmarks"]["config"]["num_anchors"] == 512
    build = meta["build"]
    assert build["settings"]["gaussians"] == {"steps": 15, "checkpoint_every": 0}
    assert build["settings"]["longest_edge"] == 72 and build["seconds"] > 0
    assert build["settings"]["preset"] == "cpu-fast"  # the default, recorded
    assert build["total_seconds"] >= build["seconds"]
    for bad, message in [(["--set", "stepz=3"], "--set stepz: no such mapping setting"),
                         (["--set", "detector.stepz=3"], "unknown detector setting keys"),
                         (["--set", "steps"], "expected KEY=VALUE"),
                         (["--set", "steps=many"], "steps")]:
        caplog.clear()
        assert main(["map", str(tiny_synthetic_dataset), str(tmp_path / "bad"), *bad]) == 2
        assert message in caplog.text, caplog.text
    assert not (tmp_path / "bad").exists()
