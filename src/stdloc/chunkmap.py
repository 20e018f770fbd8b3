"""A chunked map directory: a scene too large for one model, as overlapping ordinary maps.

Layout::

    MAP_DIR/
      chunks.json          the plan and its state (below); "status": "complete" is written
                           last, when every chunk and the routing index are built
      routing.npz          the routing index: one VLAD vector per (chunk, photo)
                           (:class:`RoutingIndex`)
      chunks/chunk-000/    an ordinary map directory (:mod:`stdloc.mapdir`) of the chunk's views
      chunks/chunk-001/
      ...

``chunks.json``::

    {
      "format": "stdloc-chunked-map", "format_version": 1, "library_version": "0.1.0",
      "status": "building" | "complete",
      "config": {...},                      # stdloc.mapping.chunks.ChunkConfig
      "settings": {...},                    # the mapping settings every chunk was built with
      "preprocess": [...],                  # the scene's query preprocessing (e.g. "clahe")
      "scene_radius": r,                    # of all chunks' Gaussian means (evaluation scale)
      "chunks": [{"name": "chunk-000", "dir": "chunks/chunk-000", "center": [x, y, z],
                  "views": ["frame names", ...], "core_views": n}, ...]
    }

A chunk is written atomically by its own map stages (its ``map.json`` last), so an
interrupted build resumes chunk by chunk. :func:`is_chunked_map` tells the two kinds of map
apart; :func:`stdloc.localize.open_localizer` opens either.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.atomic import atomic_write, npz_json_object, read_npz
from stdloc.jsonio import jsonable
from stdloc.mapdir import MapFormatError, atomic_write_json
from stdloc.retrieval import GlobalIndex

__all__ = ["CHUNKS_DIR", "CHUNKS_JSON", "ChunkEntry", "ChunkPlan", "ROUTING_NPZ", "RoutingIndex",
           "is_chunked_map", "load_routing", "read_chunk_plan", "save_routing",
           "write_chunk_plan"]

CHUNKS_JSON = "chunks.json"
CHUNKS_DIR = "chunks"
ROUTING_NPZ = "routing.npz"
FORMAT_NAME = "stdloc-chunked-map"
FORMAT_VERSION = 1
STATUS_BUILDING = "building"
STATUS_COMPLETE = "complete"


def is_chunked_map(map_dir: str | os.PathLike[str]) -> bool:
    """Whether ``map_dir`` holds a chunked map (its ``chunks.json``), complete or not."""
    return (Path(map_dir) / CHUNKS_JSON).is_file()


@dataclass(frozen=True)
class ChunkEntry:
    """One chunk of the plan.

    Attributes:
        name: its name (``chunk-000``).
        center: the centroid of its core views' camera centres. # [3]
        views: the mapping frames it is built from, core views first (by name).
        core_views: how many of ``views`` are its own (the rest are the overlap with its
            neighbours).
    """

    name: str
    center: tuple[float, float, float]
    views: tuple[str, ...]
    core_views: int

    @property
    def dir(self) -> str:
        """Its map directory relative to the chunked map's."""
        return f"{CHUNKS_DIR}/{self.name}"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dir": self.dir, "center": list(self.center),
                "views": list(self.views), "core_views": self.core_views}


@dataclass(frozen=True)
class ChunkPlan:
    """The content of ``chunks.json`` (module docstring)."""

    chunks: tuple[ChunkEntry, ...]
    config: dict[str, Any]
    settings: dict[str, Any]
    preprocess: tuple[str, ...] = ()
    status: str = STATUS_BUILDING
    scene_radius: float | None = None

    @property
    def centers(self) -> np.ndarray:
        """The chunks' centres. # [K, 3]"""
        return np.array([c.center for c in self.chunks], dtype=np.float64).reshape(-1, 3)

    def same_plan(self, other: ChunkPlan) -> bool:
        """The same chunks, chunk config and mapping settings (what a resumed build needs),
        the two as written (``inf`` is written as null)."""
        return (self.chunks == other.chunks
                and jsonable([self.config, self.settings])
                == jsonable([other.config, other.settings]))

    def to_dict(self) -> dict[str, Any]:
        from stdloc import __version__

        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                "library_version": __version__, "status": self.status, "config": self.config,
                "settings": self.settings, "preprocess": list(self.preprocess),
                "scene_radius": self.scene_radius,
                "chunks": [c.to_dict() for c in self.chunks]}


def write_chunk_plan(map_dir: str | os.PathLike[str], plan: ChunkPlan) -> Path:
    """Write ``chunks.json`` atomically."""
    return atomic_write_json(Path(map_dir) / CHUNKS_JSON, plan.to_dict())


def _chunk_entry(item: Any, path: Path, i: int) -> ChunkEntry:
    field = f"chunks[{i}]"
    if not isinstance(item, Mapping):
        raise MapFormatError(f"{path}: field {field!r}: expected an object, got {item!r}")
    for key, ok, expected in (
            ("name", lambda v: isinstance(v, str) and bool(v) and "/" not in v, "a name"),
            ("center", lambda v: isinstance(v, list) and len(v) == 3
             and all(isinstance(x, (int, float)) for x in v), "3 numbers"),
            ("views", lambda v: isinstance(v, list) and len(v) > 0
             and all(isinstance(x, str) for x in v), "a non-empty list of frame names"),
            ("core_views", lambda v: isinstance(v, int) and v >= 1, "an int >= 1")):
        if key not in item:
            raise MapFormatError(f"{path}: missing field '{field}.{key}'")
        if not ok(item[key]):
            raise MapFormatError(f"{path}: field '{field}.{key}': expected {expected}, got "
                                 f"{item[key]!r}")
    return ChunkEntry(item["name"], tuple(float(x) for x in item["center"]),
                      tuple(item["views"]), int(item["core_views"]))


def read_chunk_plan(map_dir: str | os.PathLike[str], *, complete: bool = True) -> ChunkPlan:
    """Read and check ``chunks.json``.

    Args:
        map_dir: the chunked map directory.
        complete: require ``"status": "complete"`` (every chunk and the routing index built).

    Raises:
        MapFormatError: missing, not JSON, another format or version, a bad field (named),
            or not complete when ``complete``.
    """
    path = Path(map_dir) / CHUNKS_JSON
    if not path.is_file():
        raise MapFormatError(f"{path}: not found; {Path(map_dir)} is not a chunked stdloc map")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise MapFormatError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(meta, Mapping) or meta.get("format") != FORMAT_NAME:
        got = meta.get("format") if isinstance(meta, Mapping) else type(meta).__name__
        raise MapFormatError(f"{path}: field 'format': expected {FORMAT_NAME!r}, got {got!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise MapFormatError(f"{path}: field 'format_version': expected {FORMAT_VERSION}, got "
                             f"{meta.get('format_version')!r}")
    status = meta.get("status")
    if status not in (STATUS_BUILDING, STATUS_COMPLETE):
        raise MapFormatError(f"{path}: field 'status': expected 'building' or 'complete', got "
                             f"{status!r}")
    if complete and status != STATUS_COMPLETE:
        raise MapFormatError(f"{path}: field 'status' is {status!r}: the chunked map is not "
                             "complete (rerun the same `stdloc map --chunks` to resume it)")
    chunks = meta.get("chunks")
    if not isinstance(chunks, list) or not chunks:
        raise MapFormatError(f"{path}: field 'chunks': expected a non-empty list, got "
                             f"{chunks!r}")
    for key in ("config", "settings"):
        if not isinstance(meta.get(key), Mapping):
            raise MapFormatError(f"{path}: field {key!r}: expected an object, got "
                                 f"{meta.get(key)!r}")
    radius = meta.get("scene_radius")
    return ChunkPlan(tuple(_chunk_entry(c, path, i) for i, c in enumerate(chunks)),
                     dict(meta["config"]), dict(meta["settings"]),
                     tuple(meta.get("preprocess") or ()), status,
                     None if radius is None else float(radius))


# -- routing -------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RoutingIndex:
    """Every chunk's photos in one retrieval index (:mod:`stdloc.retrieval`), for choosing
    the chunks a query is localized in.

    Attributes:
        index: the VLAD vectors over one vocabulary trained on all chunks' photos; entry
            ``e`` is photo ``photo[e]`` of chunk ``chunk[e]``.
        chunk: each entry's chunk. # [E] int64
        photo: each entry's photo within its chunk's ``photos.npz``. # [E] int64
        longest_edge: the photos' keypoint resolution (the query is described at it).
        match_scale: the median number of mutual matches a mapping photo has with its best
            other photo (sampled at mapping time): the scale of a query's routing matches.
    """

    index: GlobalIndex
    chunk: np.ndarray
    photo: np.ndarray
    longest_edge: int
    match_scale: float = 0.0


def save_routing(routing: RoutingIndex, path: str | os.PathLike[str]) -> Path:
    """Write ``routing.npz`` atomically."""
    arrays = {"format": np.array("stdloc-routing"), "vocabulary": routing.index.vocabulary,
              "index": routing.index.to_bytes(), "chunk": routing.chunk.astype(np.int64),
              "photo": routing.photo.astype(np.int64),
              "config": np.array(json.dumps({"longest_edge": routing.longest_edge,
                                             "match_scale": routing.match_scale}))}
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def load_routing(path: str | os.PathLike[str], num_chunks: int) -> RoutingIndex:
    """Read ``routing.npz`` and check it against a plan of ``num_chunks`` chunks.

    Raises:
        MapFormatError: missing, unreadable, or inconsistent (the message names the key).
    """
    path = Path(path)
    data = read_npz(path, MapFormatError, "rerun `stdloc map --chunks` to build it")
    for key in ("format", "vocabulary", "index", "chunk", "photo", "config"):
        if key not in data:
            raise MapFormatError(f"{path}: missing key {key!r}")
    try:
        index = GlobalIndex.from_bytes(np.asarray(data["vocabulary"]), np.asarray(data["index"]))
    except (RuntimeError, ValueError) as err:
        raise MapFormatError(f"{path}: key 'index': not a readable index ({err})") from err
    chunk, photo = np.asarray(data["chunk"], np.int64), np.asarray(data["photo"], np.int64)
    if chunk.shape != (len(index),) or photo.shape != (len(index),):
        raise MapFormatError(f"{path}: keys 'chunk' and 'photo': expected shape "
                             f"({len(index)},), got {chunk.shape} and {photo.shape}")
    if len(chunk) and (chunk.min() < 0 or chunk.max() >= num_chunks):
        raise MapFormatError(f"{path}: key 'chunk': expected chunk indices in [0, "
                             f"{num_chunks}), got [{chunk.min()}, {chunk.max()}]")
    config = npz_json_object(data, path, "config", MapFormatError)
    return RoutingIndex(index, chunk, photo, int(config.get("longest_edge", 0)),
                        float(config.get("match_scale", 0.0)))
