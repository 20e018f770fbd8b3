"""The map directory: a versioned, self-describing on-disk map shared by mapping and localization.

Layout::

    MAP_DIR/
      map.json        metadata (below); written last, it marks the map as complete
      gaussians.ply   Feature Gaussians (3DGS PLY + feat_* channels), stage "gaussians"
      landmarks.npz   sampled landmarks (stdloc.landmarks), stage "landmarks"
      detector.pt     scene-specific detector, config + state dict (stdloc.detector),
                      stage "detector"
      photos.npz      the mapping photos' keypoints, descriptors, tracks and retrieval
                      index (stdloc.photodb, read memory-mapped), stage "photos" (optional)
      checkpoints/    resumable training state (removed when a stage completes)
      cache/          resized training images and their features (while mapping; kept on request)

``map.json`` (format version :data:`FORMAT_VERSION`)::

    {
      "format": "stdloc-map",
      "format_version": 1,
      "library_version": "0.1.0",                 # stdloc.__version__ that wrote it
      "camera_convention": "opencv_w2c",          # see stdloc.cameras
      "feature_extractor": {"name": "alike-t", "dim": 64, "stride": 1},
      "working_resolution": {"longest_edge": 160, "sizes": [[160, 120]]},
      "scene_bounds": {"min": [x, y, z], "max": [x, y, z], "center": [x, y, z],
                       "camera_extent": r},       # of the Gaussian means / camera centres
      "stages": {
        "gaussians": {"status": "complete", "file": "gaussians.ply", "num_gaussians": N,
                      "sh_degree": 3, "feature_dim": 64, "sha256": "...",
                      "config": {...}, "metrics": {...}, "finished_at": "..."}
      }
    }

Later stages (``landmarks``, ``detector``, ``photos``) add their own entry under ``stages`` with
:func:`update_stage`. Every write goes through :func:`atomic_write_bytes` (temp file in the same
directory, fsync, ``os.replace``; the helpers live in :mod:`stdloc.atomic` and are
re-exported here), so a reader never sees a half-written file, and
:func:`load_map` checks the version and every shape and says which file and field is wrong,
with what was expected and what was found.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from stdloc.atomic import (
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)
from stdloc.gaussians import FeatureGaussians, load_ply
from stdloc.hashing import file_sha256

__all__ = [
    "CACHE_DIR",
    "CAMERA_CONVENTION",
    "CHECKPOINTS_DIR",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "GAUSSIANS_PLY",
    "MAP_JSON",
    "STAGE_COMPLETE",
    "LoadedMap",
    "MapFormatError",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "camera_extent",
    "load_map",
    "new_map_meta",
    "read_map_json",
    "save_map_json",
    "update_stage",
    "validate_map_meta",
]

logger = logging.getLogger(__name__)

FORMAT_NAME = "stdloc-map"
#: Bumped whenever the meaning or layout of a map directory changes.
FORMAT_VERSION = 1
CAMERA_CONVENTION = "opencv_w2c"
MAP_JSON = "map.json"
GAUSSIANS_PLY = "gaussians.ply"
CHECKPOINTS_DIR = "checkpoints"
CACHE_DIR = "cache"
STAGE_COMPLETE = "complete"


class MapFormatError(ValueError):
    """A map directory is missing, incomplete or inconsistent; the message names file and field."""


# -- map.json -----------------------------------------------------------------------------------


def new_map_meta(
    *,
    extractor_name: str,
    feature_dim: int,
    extractor_stride: int,
    longest_edge: int | None,
    sizes: list[tuple[int, int]],
    scene_bounds: Mapping[str, Any],
) -> dict[str, Any]:
    """A fresh ``map.json`` dict with no stages yet.

    Args:
        extractor_name: registry name of the feature extractor.
        feature_dim: its descriptor dimension D (= the Gaussians' feature dimension).
        extractor_stride: its stride (input pixels per feature pixel).
        longest_edge: working resolution (``None``: native).
        sizes: distinct working image sizes ``(width, height)``.
        scene_bounds: ``min``, ``max``, ``center`` (3 floats each) and ``camera_extent``.
    """
    from stdloc import __version__

    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "library_version": __version__,
        "camera_convention": CAMERA_CONVENTION,
        "feature_extractor": {"name": extractor_name, "dim": int(feature_dim),
                              "stride": int(extractor_stride)},
        "working_resolution": {"longest_edge": longest_edge,
                               "sizes": [[int(w), int(h)] for w, h in sizes]},
        "scene_bounds": {k: (float(v) if k == "camera_extent" else [float(x) for x in v])
                         for k, v in scene_bounds.items()},
        "stages": {},
    }


def _fail(file: Path, field: str, expected: str, got: Any) -> MapFormatError:
    return MapFormatError(f"{file}: field {field!r}: expected {expected}, got {got!r}")


def _get(meta: Mapping[str, Any], file: Path, field: str) -> Any:
    """``meta[a][b]...`` for the dotted ``field``; MapFormatError naming it if missing."""
    node: Any = meta
    parts = field.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, Mapping):
            raise _fail(file, ".".join(parts[:i]), "an object", node)
        if part not in node:
            raise MapFormatError(f"{file}: missing field {field!r}")
        node = node[part]
    return node


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_vec3(x: Any) -> bool:
    return (isinstance(x, list) and len(x) == 3
            and all(isinstance(v, (int, float)) and math.isfinite(v) for v in x))


def validate_map_meta(meta: Any, file: str | os.PathLike[str] = MAP_JSON) -> None:
    """Check a ``map.json`` dict; raise :class:`MapFormatError` naming the first bad field.

    Checks the format name and version, the library version, the camera convention, the
    feature extractor (name, ``dim > 0``, ``stride >= 1``), the working resolution, the scene
    bounds and that every stage entry is an object with a ``status``.
    """
    file = Path(file)
    if not isinstance(meta, Mapping):
        raise _fail(file, "<root>", "a JSON object", type(meta).__name__)
    fmt = _get(meta, file, "format")
    if fmt != FORMAT_NAME:
        raise _fail(file, "format", repr(FORMAT_NAME), fmt)
    version = _get(meta, file, "format_version")
    if not _is_int(version) or version != FORMAT_VERSION:
        hint = (" (written by a newer stdloc; upgrade)" if _is_int(version)
                and version > FORMAT_VERSION else "")
        raise MapFormatError(f"{file}: field 'format_version': expected {FORMAT_VERSION}, got "
                             f"{version!r}{hint}")
    checks: list[tuple[str, Callable[[Any], bool], str]] = [
        ("library_version", lambda v: isinstance(v, str) and bool(v), "a version string"),
        ("camera_convention", lambda v: v == CAMERA_CONVENTION, repr(CAMERA_CONVENTION)),
        ("feature_extractor.name", lambda v: isinstance(v, str) and bool(v), "a name"),
        ("feature_extractor.dim", lambda v: _is_int(v) and v > 0, "an int > 0"),
        ("feature_extractor.stride", lambda v: _is_int(v) and v >= 1, "an int >= 1"),
        ("working_resolution.longest_edge", lambda v: v is None or (_is_int(v) and v > 0),
         "null or an int > 0"),
        ("working_resolution.sizes",
         lambda v: isinstance(v, list) and all(
             isinstance(s, list) and len(s) == 2 and all(_is_int(x) and x > 0 for x in s)
             for s in v), "a list of [width, height]"),
        ("scene_bounds.min", _is_vec3, "3 finite numbers"),
        ("scene_bounds.max", _is_vec3, "3 finite numbers"),
        ("scene_bounds.center", _is_vec3, "3 finite numbers"),
        ("scene_bounds.camera_extent",
         lambda v: isinstance(v, (int, float)) and math.isfinite(v) and v >= 0,
         "a finite number >= 0"),
        ("stages", lambda v: isinstance(v, Mapping), "an object"),
    ]
    for field, ok, expected in checks:
        value = _get(meta, file, field)
        if not ok(value):
            raise _fail(file, field, expected, value)
    for name, stage in meta["stages"].items():
        if not isinstance(stage, Mapping) or not isinstance(stage.get("status"), str):
            raise _fail(file, f"stages.{name}", "an object with a 'status' string", stage)


def save_map_json(map_dir: str | os.PathLike[str], meta: Mapping[str, Any]) -> Path:
    """Validate ``meta`` and write it atomically as ``map_dir/map.json``; returns the path."""
    path = Path(map_dir) / MAP_JSON
    validate_map_meta(meta, path)
    atomic_write_json(path, dict(meta))
    logger.debug("wrote %s", path)
    return path


def read_map_json(map_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate ``map_dir/map.json``.

    Raises:
        MapFormatError: missing (the map is not complete, or not a map directory), not
            JSON, or invalid (see :func:`validate_map_meta`).
    """
    path = Path(map_dir) / MAP_JSON
    if not path.is_file() and (Path(map_dir) / "chunks.json").is_file():
        raise MapFormatError(
            f"{path}: not found; {Path(map_dir)} is a chunked map (chunks.json): open it with "
            "stdloc.localize.open_localizer, or one chunk's folder under chunks/")
    if not path.is_file():
        raise MapFormatError(
            f"{path}: not found; {Path(map_dir)} is not a complete stdloc map directory "
            "(map.json is written last, when the first mapping stage finishes)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise MapFormatError(f"{path}: not valid JSON ({err})") from err
    validate_map_meta(meta, path)
    return meta


def camera_extent(meta: Mapping[str, Any]) -> float:
    """A map's camera extent (``scene_bounds.camera_extent`` of its ``map.json``, 1.0 where
    absent): the photo retrieval's distance scale."""
    return float(meta.get("scene_bounds", {}).get("camera_extent") or 1.0)


def update_stage(map_dir: str | os.PathLike[str], name: str,
                 record: Mapping[str, Any]) -> Path:
    """Add or replace the stage ``name`` of an existing map and rewrite map.json atomically."""
    meta = read_map_json(map_dir)
    meta["stages"][name] = dict(record)
    return save_map_json(map_dir, meta)


# -- loading ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LoadedMap:
    """A map directory read by :func:`load_map`.

    Attributes:
        path: the map directory.
        meta: the validated ``map.json``.
        gaussians: the Feature Gaussians (None if not loaded).
    """

    path: Path
    meta: dict[str, Any]
    gaussians: FeatureGaussians | None

    @property
    def feature_dim(self) -> int:
        return int(self.meta["feature_extractor"]["dim"])

    @property
    def extractor_name(self) -> str:
        return str(self.meta["feature_extractor"]["name"])

    def _photo_extractor_record(self) -> dict[str, Any]:
        """``stages.photos.extractor`` (empty: a record from before the field, or no photos
        stage)."""
        return (self.stage("photos") or {}).get("extractor") or {}

    @property
    def photo_extractor_name(self) -> str:
        """The extractor of the photos stage's keypoints (the map's own where the record
        names none)."""
        return str(self._photo_extractor_record().get("name") or self.extractor_name)

    @property
    def photo_feature_dim(self) -> int:
        """The photos' descriptor dimension (:attr:`photo_extractor_name`'s)."""
        return int(self._photo_extractor_record().get("dim") or self.feature_dim)

    def stage(self, name: str) -> dict[str, Any] | None:
        """The record of stage ``name``, or None if that stage has not run."""
        return self.meta["stages"].get(name)


def _check_gaussians_stage(meta: Mapping[str, Any], json_path: Path) -> Mapping[str, Any]:
    """The ``stages.gaussians`` record, checked to be complete and well-typed."""
    stage = meta["stages"].get("gaussians")
    if stage is None:
        raise MapFormatError(f"{json_path}: missing field 'stages.gaussians' (stage 1 not run)")
    if stage["status"] != STAGE_COMPLETE:
        raise _fail(json_path, "stages.gaussians.status", repr(STAGE_COMPLETE), stage["status"])
    for field, ok, expected in [
        ("file", lambda v: isinstance(v, str) and bool(v), "a file name"),
        ("num_gaussians", lambda v: _is_int(v) and v >= 0, "an int >= 0"),
        ("sh_degree", lambda v: v in (0, 1, 2, 3), "0, 1, 2 or 3"),
        ("feature_dim", lambda v: _is_int(v) and v > 0, "an int > 0"),
    ]:
        value = _get(stage, json_path, field)
        if not ok(value):
            raise _fail(json_path, f"stages.gaussians.{field}", expected, value)
    if stage["feature_dim"] != meta["feature_extractor"]["dim"]:
        raise _fail(json_path, "stages.gaussians.feature_dim",
                    f"feature_extractor.dim = {meta['feature_extractor']['dim']}",
                    stage["feature_dim"])
    return stage


def load_map(
    map_dir: str | os.PathLike[str],
    *,
    load_gaussians: bool = True,
    verify_checksum: bool = False,
    device: torch.device | str = "cpu",
) -> LoadedMap:
    """Open a map directory, checking version, completeness and every shape.

    Args:
        map_dir: the map directory.
        load_gaussians: also read ``gaussians.ply`` and check it against ``map.json``
            (count, feature dimension, SH degree).
        verify_checksum: also compare the PLY's SHA-256 with the recorded one.
        device: device of the loaded Gaussians.

    Returns:
        The :class:`LoadedMap`.

    Raises:
        MapFormatError: (a ``ValueError``) naming the file, the field, what was expected and
            what was found: no / invalid map.json, wrong format version, stage "gaussians"
            missing or incomplete, the PLY missing or disagreeing with map.json.
    """
    from stdloc import __version__

    map_dir = Path(map_dir)
    meta = read_map_json(map_dir)
    json_path = map_dir / MAP_JSON
    if meta["library_version"] != __version__:
        logger.warning("%s was written by stdloc %s; this is stdloc %s (the format version "
                       "matches, but results may differ from that version's)", json_path,
                       meta["library_version"], __version__)
    stage = _check_gaussians_stage(meta, json_path)
    ply_path = map_dir / stage["file"]
    if not ply_path.is_file():
        raise MapFormatError(f"{ply_path}: missing (listed in {json_path} as "
                             "'stages.gaussians.file')")
    if verify_checksum and "sha256" in stage and file_sha256(ply_path) != stage["sha256"]:
        raise MapFormatError(f"{ply_path}: SHA-256 differs from 'stages.gaussians.sha256' in "
                             f"{json_path} (file modified or corrupt)")
    gaussians = None
    if load_gaussians:
        gaussians = load_ply(ply_path, device=device)
        for what, field, expected, got in [
            ("Gaussian count", "stages.gaussians.num_gaussians", stage["num_gaussians"],
             len(gaussians)),
            ("feature dimension (feat_* properties)", "feature_extractor.dim",
             meta["feature_extractor"]["dim"], gaussians.feature_dim),
            ("SH degree (f_rest_* properties)", "stages.gaussians.sh_degree",
             stage["sh_degree"], gaussians.sh_degree),
        ]:
            if expected != got:
                raise MapFormatError(
                    f"{ply_path}: {what} is {got}, but field {field!r} of {json_path} "
                    f"expects {expected}")
    return LoadedMap(map_dir, meta, gaussians)
