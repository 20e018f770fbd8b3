"""Write a :class:`Scene` in the real datasets' layouts (7-Scenes, Cambridge, Blender/nerfstudio).

Used to build small test fixtures in the exact file formats the readers parse, and to hand a
stdloc scene (e.g. the synthetic room) to other tools. Every exporter copies or converts the
images, writes the metadata files and returns ``{frame name: name in the export}``.

* :func:`export_7scenes`: train frames in sequences ``seq-01``, ``seq-02`` (halves), test frames
  in ``seq-03``; ``TrainSplit.txt`` / ``TestSplit.txt``; the COLMAP model (text, as the
  reference models) in ``sparse/0`` with ``list_test.txt``.
* :func:`export_cambridge`: images ``seq1/frameNNNNN.png`` (train) and ``seq2/...`` (test);
  ``dataset_train.txt`` / ``dataset_test.txt`` (centre + world-to-camera quaternion);
  ``reconstruction.nvm`` with ``.jpg`` names as in the real dataset, the focal length, an
  optional radial distortion and the points with their measurements in the train views.
* :func:`export_blender`: Blender (``transforms_{train,test}.json`` with ``camera_angle_x``) or
  nerfstudio (``transforms.json`` with ``fl_x ...`` and split lists, optionally a PLY) layout,
  OpenGL camera-to-world matrices, images optionally made RGBA.
"""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from stdloc.atomic import atomic_write, atomic_write_text
from stdloc.data.blender import OPENGL_TO_OPENCV
from stdloc.data.colmap import write_colmap
from stdloc.data.frames import Frame, Scene
from stdloc.data.nvm import NvmCamera, NvmModel, write_nvm
from stdloc.geometry import project_points, rotmat_to_quat
from stdloc.imageio import read_rgb

__all__ = ["default_alpha", "export_7scenes", "export_blender", "export_cambridge",
           "nvm_distort"]

logger = logging.getLogger(__name__)


def _centred_square_pixels(frames: Sequence[Frame], what: str) -> None:
    for f in frames:
        c = f.camera
        if (not np.isclose(c.fx, c.fy, rtol=1e-12, atol=0)
                or not np.isclose(c.cx, c.width / 2.0, rtol=0, atol=1e-9)
                or not np.isclose(c.cy, c.height / 2.0, rtol=0, atol=1e-9)):
            raise ValueError(f"{what} stores one focal length and the principal point at the "
                             f"image centre; frame {f.name!r} has {c}")


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)


def export_7scenes(scene: Scene, out_dir: str | os.PathLike, *, text: bool = True
                   ) -> dict[str, str]:
    """Write ``scene`` as a 7-Scenes scene folder with a COLMAP reference model.

    Args:
        scene: frames to export (their images are copied; they must be PNGs).
        out_dir: the scene folder.
        text: write the model as text (as the published reference models) or binary.

    Returns:
        ``{frame name: seq-XX/frame-XXXXXX.color.png}``.
    """
    out = Path(out_dir)
    train, test = scene.split("train"), scene.split("test")
    half = (len(train) + 1) // 2
    groups = [(1, train[:half]), (2, train[half:]), (3, test)]
    names: dict[str, str] = {}
    exported: list[Frame] = []
    for seq, frames in groups:
        for i, f in enumerate(frames):
            name = f"seq-{seq:02d}/frame-{i:06d}.color.png"
            _copy(f.image_path, out / name)
            names[f.name] = name
            exported.append(Frame(name, out / name, f.camera, f.split))
    model = write_colmap(out / "sparse" / "0", exported, scene.points, text=text)
    atomic_write_text(out / "TrainSplit.txt", "sequence1\nsequence2\n")
    atomic_write_text(out / "TestSplit.txt", "sequence3\n")
    atomic_write_text(model / "list_test.txt",
                      "".join(f"{f.name}\n" for f in exported if f.split == "test"))
    return names


def nvm_distort(u: np.ndarray, k: float, iterations: int = 30) -> np.ndarray:
    """Measured (distorted) normalised points ``d`` with ``d (1 + k |d|^2) = u``. # [N, 2]

    Solved by fixed-point iteration ``d <- u / (1 + k |d|^2)`` (converges for ``|k| |u|^2``
    well below 1, as for any real camera).
    """
    u = np.asarray(u, dtype=np.float64)
    d = u.copy()
    for _ in range(iterations):
        d = u / (1.0 + k * (d ** 2).sum(-1, keepdims=True))
    return d


def export_cambridge(scene: Scene, out_dir: str | os.PathLike, *, radial: float = 0.0,
                     max_views_per_point: int = 4) -> dict[str, str]:
    """Write ``scene`` as a Cambridge Landmarks scene folder (lists + NVM + images).

    Args:
        scene: frames to export (square pixels, centred principal point; PNG images).
        out_dir: the scene folder.
        radial: VisualSFM radial distortion written for every camera; measurements are
            distorted with it (the images themselves are copied unchanged).
        max_views_per_point: a point gets measurements in at most this many train views
            that see it (in front and inside the image).

    Returns:
        ``{frame name: seqN/frameNNNNN.png}``.
    """
    out = Path(out_dir)
    frames = scene.split("train") + scene.split("test")
    _centred_square_pixels(frames, "Cambridge Landmarks' NVM")
    names: dict[str, str] = {}
    lists = {"train": [], "test": []}
    cameras: list[NvmCamera] = []
    for split, seq in (("train", 1), ("test", 2)):
        for i, f in enumerate(scene.split(split), start=1):
            name = f"seq{seq}/frame{i:05d}.png"
            _copy(f.image_path, out / name)
            names[f.name] = name
            q = rotmat_to_quat(f.camera.R)
            c = f.camera.center
            lists[split].append(" ".join([name, *(repr(float(v)) for v in (*c, *q))]))
            cameras.append(NvmCamera(name[:-4] + ".jpg", f.camera.fx, q, c, radial))
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for split, lines in lists.items():
        atomic_write_text(out / f"dataset_{split}.txt", header + "\n".join(lines) + "\n")
    xyz = scene.points.xyz if scene.points is not None else np.zeros((0, 3))
    rgb = (np.round(scene.points.rgb * 255) if scene.points is not None else np.zeros((0, 3)))
    obs_p, obs_c, obs_f, obs_xy = [], [], [], []
    counts = np.zeros(len(xyz), dtype=np.int64)
    for ci, f in enumerate(frames):
        if f.split != "train":
            continue
        cam = f.camera
        uv, z = project_points(xyz, cam.K, cam.w2c)
        ok = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height) & (counts < max_views_per_point)
        idx = np.flatnonzero(ok)
        counts[idx] += 1
        norm = (uv[idx] - [cam.cx, cam.cy]) / cam.fx
        meas = nvm_distort(norm, radial) * cam.fx if radial else norm * cam.fx
        obs_p.append(idx)
        obs_c.append(np.full(len(idx), ci))
        obs_f.append(np.arange(len(idx)))
        obs_xy.append(meas)
    def cat(parts: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(shape)

    model = NvmModel(cameras, xyz, rgb, cat(obs_p, (0,)), cat(obs_c, (0,)), cat(obs_f, (0,)),
                     cat(obs_xy, (0, 2)))
    write_nvm(out / "reconstruction.nvm", model)
    return names


def default_alpha(width: int, height: int) -> np.ndarray:
    """A deterministic alpha pattern covering 0..255 (``(7u + 13v) mod 256``). # [H, W] uint8"""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    return ((7 * u + 13 * v) % 256).astype(np.uint8)


def _c2w_opengl(frame: Frame) -> list[list[float]]:
    return (frame.camera.c2w @ OPENGL_TO_OPENCV).tolist()


def export_blender(
    scene: Scene,
    out_dir: str | os.PathLike,
    *,
    layout: str = "blender",
    alpha: Callable[[int, int], np.ndarray] | None = default_alpha,
    with_points: bool = False,
    alphas: Mapping[str, np.ndarray] | None = None,
) -> dict[str, str]:
    """Write ``scene`` as a Blender or nerfstudio dataset.

    Args:
        scene: frames to export (Blender layout: shared square-pixel intrinsics with a centred
            principal point, since only ``camera_angle_x`` is stored).
        out_dir: the dataset folder.
        layout: ``"blender"`` (``transforms_train.json`` + ``transforms_test.json``, file paths
            without extension) or ``"nerfstudio"`` (``transforms.json`` with ``fl_x, fl_y, cx,
            cy, w, h``, ``train_filenames`` / ``test_filenames``).
        alpha: ``(width, height) -> alpha [H, W] uint8`` making every image RGBA (the RGB
            is kept), or None to write RGB images.
        with_points: nerfstudio only: write ``points3D.ply`` and ``ply_file_path``.
        alphas: per-frame alpha masks by frame name (``[H, W]`` uint8), used instead of
            ``alpha`` for the frames they name (an object's silhouette, say).

    Returns:
        ``{frame name: exported image path relative to out_dir}``.
    """
    if layout not in ("blender", "nerfstudio"):
        raise ValueError(f"layout must be 'blender' or 'nerfstudio', got {layout!r}")
    out = Path(out_dir)
    names: dict[str, str] = {}
    entries: dict[str, list[dict]] = {"train": [], "test": []}
    for split in ("train", "test"):
        for i, f in enumerate(scene.split(split)):
            rel = f"{split}/r_{i}.png" if layout == "blender" else f"images/{split}_{i:04d}.png"
            rgb = read_rgb(f.image_path)
            a = (alphas[f.name] if alphas is not None and f.name in alphas
                 else alpha(rgb.shape[1], rgb.shape[0]) if alpha is not None else None)
            img = np.concatenate([rgb, a[..., None]], -1) if a is not None else rgb
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="PNG")
            atomic_write(out / rel, lambda fh, b=buf: fh.write(b.getvalue()))
            names[f.name] = rel
            file_path = f"./{rel[:-4]}" if layout == "blender" else rel
            entries[split].append({"file_path": file_path, "transform_matrix": _c2w_opengl(f)})
    frames = scene.split("train") + scene.split("test")
    cam0 = frames[0].camera
    if layout == "blender":
        _centred_square_pixels(frames, "the Blender layout")
        if any(not np.isclose(f.camera.fx, cam0.fx, rtol=1e-12, atol=0) for f in frames):
            raise ValueError("the Blender layout stores one camera_angle_x for all frames")
        angle = 2.0 * float(np.arctan(0.5 * cam0.width / cam0.fx))
        for split in ("train", "test"):
            doc = {"camera_angle_x": angle, "frames": entries[split]}
            atomic_write_text(out / f"transforms_{split}.json", json.dumps(doc, indent=2))
        return names
    doc: dict = {"camera_model": "OPENCV", "fl_x": cam0.fx, "fl_y": cam0.fy, "cx": cam0.cx,
                 "cy": cam0.cy, "w": cam0.width, "h": cam0.height,
                 "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    all_entries = []
    for split in ("train", "test"):
        for f, e in zip(scene.split(split), entries[split], strict=True):
            c = f.camera
            if not np.allclose([c.fx, c.fy, c.cx, c.cy, c.width, c.height],
                               [cam0.fx, cam0.fy, cam0.cx, cam0.cy, cam0.width, cam0.height]):
                e.update({"fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy,
                          "w": c.width, "h": c.height})
            all_entries.append(e)
    doc["frames"] = all_entries
    doc["train_filenames"] = [e["file_path"] for e in entries["train"]]
    doc["test_filenames"] = [e["file_path"] for e in entries["test"]]
    if with_points and scene.points is not None:
        import plyfile

        pts = scene.points
        vert = np.empty(len(pts), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"),
                                         ("red", "u1"), ("green", "u1"), ("blue", "u1")])
        for k, col in zip(("x", "y", "z"), pts.xyz.T, strict=True):
            vert[k] = col
        rgb8 = np.clip(np.round(pts.rgb * 255), 0, 255).astype(np.uint8)
        for k, col in zip(("red", "green", "blue"), rgb8.T, strict=True):
            vert[k] = col
        ply = plyfile.PlyData([plyfile.PlyElement.describe(vert, "vertex")])
        atomic_write(out / "points3D.ply", lambda fh: ply.write(fh))
        doc["ply_file_path"] = "points3D.ply"
    atomic_write_text(out / "transforms.json", json.dumps(doc, indent=2))
    return names
