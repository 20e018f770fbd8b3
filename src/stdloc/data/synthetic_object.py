"""A synthetic object-centric scene: a textured object on a uniform white background.

The object-centric counterpart of the synthetic room (:mod:`stdloc.data.synthetic`), made
to test what a room never shows: most of every image is an empty, uniform background, and
the cameras orbit the object looking inwards (the case of a Blender / NeRF-synthetic scene
or a turntable capture). The object is a few textured axis-aligned boxes stacked into one
shape, ray-cast exactly with the room's machinery; everything else is transparent. The
dataset is written in the Blender layout (``transforms_{train,test}.json``, RGBA PNGs whose
alpha is the object's silhouette), so reading it composites the images on white and the map
trains on a white background, as for any Blender scene.

:func:`generate_object_scene` writes ``out_dir`` and returns it; the same config gives the
same files. :func:`object_radius` is the scene scale used for scale-relative recall
thresholds (the object's bounding-sphere radius).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from stdloc.atomic import atomic_write_text
from stdloc.cameras import Camera
from stdloc.data.frames import Frame, Scene
from stdloc.data.synthetic import TEXTURE_IMAGES, SyntheticConfig, SyntheticRoom
from stdloc.geometry import look_at
from stdloc.progress import progress_bar

__all__ = ["ObjectSceneConfig", "generate_object_scene", "object_boxes", "object_radius"]

logger = logging.getLogger(__name__)

_FORMAT = "stdloc-synthetic-object"


@dataclass(frozen=True)
class ObjectSceneConfig:
    """Everything that defines the object scene; same config -> the same files.

    Attributes:
        seed: seed of the texture cells and the orbit jitter.
        width: image width in pixels.
        height: image height in pixels.
        fov_deg: horizontal field of view in degrees.
        num_train: mapping views (an orbit, elevations alternating in the range).
        num_test: query views (between the mapping azimuths, at their own elevations).
        distance: camera distance to the object's centre (m).
        elevation_deg: range of camera elevations above the object's centre (degrees).
        max_cell_size: texture cell side on the object's faces (m).
    """

    seed: int = 0
    width: int = 320
    height: int = 240
    fov_deg: float = 45.0
    num_train: int = 60
    num_test: int = 20
    distance: float = 1.6
    elevation_deg: tuple[float, float] = (10.0, 45.0)
    max_cell_size: float = 0.2

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}


def object_boxes() -> np.ndarray:
    """The object: a base, a tower on it and a low side block (m). # [3, 2, 3]"""
    return np.array([
        [[-0.30, -0.20, -0.30], [0.30, 0.20, 0.05]],
        [[-0.12, -0.10, 0.05], [0.15, 0.12, 0.32]],
        [[0.30, -0.15, -0.30], [0.48, 0.10, -0.12]],
    ])


def object_radius() -> float:
    """Radius of the object's bounding sphere about its centre (m)."""
    boxes = object_boxes()
    lo, hi = boxes[:, 0].min(0), boxes[:, 1].max(0)
    return float(np.linalg.norm(hi - lo) / 2.0)


def _object_center() -> np.ndarray:
    boxes = object_boxes()
    return (boxes[:, 0].min(0) + boxes[:, 1].max(0)) / 2.0


def _build(config: ObjectSceneConfig) -> SyntheticRoom:
    """The object inside a far, invisible room (its walls are the transparent background)."""
    from stdloc.data.synthetic.room import _build_faces
    from stdloc.data.synthetic.textures import _build_atlas

    rng = np.random.default_rng(config.seed)
    lo, hi = np.array([-8.0, -8.0, -8.0]), np.array([8.0, 8.0, 8.0])
    boxes = object_boxes()
    atlas = _build_atlas(TEXTURE_IMAGES)
    faces = _build_faces(lo, hi, boxes, atlas, config.max_cell_size, rng)
    room_config = SyntheticConfig(seed=config.seed, width=config.width, height=config.height,
                                  fov_deg=config.fov_deg, room_size=(16.0, 16.0, 16.0),
                                  num_boxes=len(boxes))
    return SyntheticRoom(room_config, lo, hi, boxes, faces, atlas)


def _camera(config: ObjectSceneConfig, azimuth: float, elevation: float) -> Camera:
    f = 0.5 * config.width / math.tan(math.radians(config.fov_deg) / 2.0)
    centre = _object_center()
    e = math.radians(elevation)
    eye = centre + config.distance * np.array([math.cos(azimuth) * math.cos(e),
                                               math.sin(azimuth) * math.cos(e), math.sin(e)])
    K = np.array([[f, 0.0, config.width / 2.0], [0.0, f, config.height / 2.0], [0, 0, 1.0]])
    return Camera(K, look_at(eye, centre), config.width, config.height)


def _orbit(config: ObjectSceneConfig) -> dict[str, list[Camera]]:
    lo, hi = config.elevation_deg
    cams: dict[str, list[Camera]] = {"train": [], "test": []}
    for split, n, phase in (("train", config.num_train, 0.0), ("test", config.num_test, 0.37)):
        for i in range(n):
            az = 2.0 * math.pi * (i + phase) / n
            t = (i % 3) / 2.0 if split == "train" else 0.25 + 0.5 * ((i % 2) + 0.5) / 2.0
            cams[split].append(_camera(config, az, lo + t * (hi - lo)))
    return cams


def generate_object_scene(out_dir: str | os.PathLike[str],
                          config: ObjectSceneConfig = ObjectSceneConfig(),
                          progress: bool = True) -> Path:
    """Render the object scene and write it in the Blender layout (module docstring).

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`; a complete dataset with the same config is
        kept as it is.
    """
    from stdloc.data.export import export_blender

    out = Path(out_dir)
    marker = out / "object_scene.json"
    record = {"format": _FORMAT, "config": config.to_dict(), "radius": object_radius()}
    if marker.is_file():
        import json

        if json.loads(marker.read_text()) == record:
            return out
    room = _build(config)
    cams = _orbit(config)
    background = config.distance + 1.0  # object pixels are nearer than this
    with tempfile.TemporaryDirectory(prefix="object-scene-") as tmp:
        frames, alphas = [], {}
        for split, cs in cams.items():
            for i, cam in enumerate(progress_bar(cs, desc=f"render {split}", enabled=progress)):
                rgb, depth = room.render(cam)
                name = f"{split}_{i:03d}.png"
                path = Path(tmp) / name
                Image.fromarray(np.round(rgb * 255).astype(np.uint8)).save(path)
                alphas[name] = np.where(depth < background, 255, 0).astype(np.uint8)
                frames.append(Frame(name, path, cam, split))
        export_blender(Scene(Path(tmp), frames), out, layout="blender", alphas=alphas)
    import json

    atomic_write_text(marker, json.dumps(record, indent=2))
    logger.info("object scene: %d train / %d test views at %dx%d in %s (object radius %.3f m)",
                len(cams["train"]), len(cams["test"]), config.width, config.height, out,
                object_radius())
    return out
