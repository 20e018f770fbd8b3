"""Writing and reading synthetic room datasets on disk (generate, is_complete, load_synthetic)."""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import uuid
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

from stdloc.cameras import Camera
from stdloc.data.colmap import read_colmap, write_colmap
from stdloc.data.frames import Frame, Scene
from stdloc.data.synthetic.config import SyntheticConfig
from stdloc.data.synthetic.room import SyntheticRoom
from stdloc.data.synthetic.textures import TEXTURE_IMAGES
from stdloc.data.synthetic.trajectories import _trajectories
from stdloc.progress import progress_bar

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "generate", "is_complete", "load_synthetic"]

logger = logging.getLogger(__name__)

#: ``format`` field of ``synthetic.json``.
FORMAT_NAME = "stdloc-synthetic"
#: Bumped whenever the files :func:`generate` writes for a given config change.
FORMAT_VERSION = 1


def _frame_name(split: str, i: int) -> str:
    return f"{split}/{i:04d}.png"


def _depth_rel(name: str) -> Path:
    """Depth file of image ``name`` relative to the dataset root (``depths/<name>.npy``)."""
    return Path("depths") / Path(name).with_suffix(".npy")


def _expected_files(root: Path, names: list[str]) -> list[Path]:
    model = [root / "sparse" / "0" / f"{s}.bin" for s in ("cameras", "images", "points3D")]
    return model + [p for n in names for p in (root / "images" / n, root / _depth_rel(n))]


def is_complete(root: str | os.PathLike, config: SyntheticConfig) -> bool:
    """Whether ``root`` holds a complete dataset that :func:`generate` wrote for ``config``."""
    root = Path(root)
    try:
        meta = json.loads((root / "synthetic.json").read_text())
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            return False
        if SyntheticConfig.from_dict(meta["config"]) != config:
            return False
        names = {s: (root / f"{s}.txt").read_text().split() for s in ("train", "test")}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if len(names["train"]) != config.num_train or len(names["test"]) != config.num_test:
        return False
    return all(p.is_file() for p in _expected_files(root, names["train"] + names["test"]))


#: A view to render: ``(split, index, camera)``.
View = tuple[str, int, Camera]

#: Views per task of a rendering worker.
_VIEWS_PER_TASK = 16


def _write_view(room: SyntheticRoom, root: Path, view: View, config: SyntheticConfig) -> None:
    """Render one view and write its image and depth map under ``root``, each atomically
    (a killed run leaves no half-written file to resume from)."""
    split, i, cam = view
    name = _frame_name(split, i)
    rgb, depth = room.render(cam, config.query_lighting_change if split == "test" else 0.0)
    img_path, depth_path = root / "images" / name, root / _depth_rel(name)
    img_path.parent.mkdir(parents=True, exist_ok=True)
    depth_path.parent.mkdir(parents=True, exist_ok=True)
    part = depth_path.with_name(depth_path.name + ".part")
    with open(part, "wb") as f:
        np.save(f, depth.astype(np.float32))
    os.replace(part, depth_path)
    part = img_path.with_name(img_path.name + ".part")
    Image.fromarray(np.round(rgb * 255.0).astype(np.uint8)).save(part, format="PNG",
                                                                 compress_level=3)
    os.replace(part, img_path)  # the image last: it marks the view as written


def _view_written(root: Path, view: View) -> bool:
    name = _frame_name(view[0], view[1])
    return (root / "images" / name).is_file() and (root / _depth_rel(name)).is_file()


class _ViewWriter:
    """A rendering worker's room, built once per worker process from the config (the same
    room as the parent's: :meth:`SyntheticRoom._from_rng` on the config's seed)."""

    room: SyntheticRoom | None = None
    config: SyntheticConfig | None = None

    @classmethod
    def start(cls, config: SyntheticConfig) -> None:
        cls.config = config
        cls.room = SyntheticRoom._from_rng(config, np.random.default_rng(config.seed))

    @classmethod
    def write(cls, root: Path, views: list[View]) -> int:
        assert cls.room is not None and cls.config is not None, "worker not started"
        for view in views:
            _write_view(cls.room, root, view, cls.config)
        return len(views)


def _render_views(room: SyntheticRoom, root: Path, views: list[View], config: SyntheticConfig,
                  workers: int) -> None:
    """Render the views not yet written under ``root`` (a resumed run skips the others), in
    ``workers`` processes (1: in this one). Each view is a pure function of the config, so
    the files do not depend on ``workers`` or on where a run was interrupted."""
    todo = [v for v in views if not _view_written(root, v)]
    if len(todo) < len(views):
        logger.info("resuming %s: %d of %d views already rendered", root, len(views) - len(todo),
                    len(views))
    bar = progress_bar(total=len(todo), desc="synthetic views", unit="view")
    with bar:
        if workers <= 1 or len(todo) <= 2 * _VIEWS_PER_TASK:  # not worth the processes
            for view in todo:
                _write_view(room, root, view, config)
                bar.update(1)
            return
        tasks = [todo[i:i + _VIEWS_PER_TASK] for i in range(0, len(todo), _VIEWS_PER_TASK)]
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_ViewWriter.start, initargs=(config,)) as pool:
            for done in pool.map(_ViewWriter.write, [root] * len(tasks), tasks):
                bar.update(done)


def _all_views(train: list[Camera], test: list[Camera]) -> Iterator[View]:
    yield from (("train", i, c) for i, c in enumerate(train))
    yield from (("test", i, c) for i, c in enumerate(test))


def _write_dataset(tmp: Path, final: Path, config: SyntheticConfig, workers: int = 1) -> None:
    """Render and write every file of the dataset into ``tmp`` (``synthetic.json`` last)."""
    rng = np.random.default_rng(config.seed)
    room = SyntheticRoom._from_rng(config, rng)
    train, test = _trajectories(config, room, rng)
    views = list(_all_views(train, test))
    _render_views(room, tmp, views, config, workers)
    names = [_frame_name(split, i) for split, i, _ in views]
    frames = [Frame(name, final / "images" / name, cam, split, final / _depth_rel(name))
              for name, (split, _, cam) in zip(names, views, strict=True)]
    logger.info("sampling %d surface points", config.total_points)
    points = room.sample_points(config.total_points, train, rng)
    write_colmap(tmp / "sparse" / "0", frames, points)
    for split in ("train", "test"):
        names = [f.name for f in frames if f.split == split]
        (tmp / f"{split}.txt").write_text("".join(n + "\n" for n in names))
    meta = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "config": config.to_dict(),
        "room": {"min": room.lo.tolist(), "max": room.hi.tolist()},
        "boxes": [{"min": b[0].tolist(), "max": b[1].tolist()} for b in room.boxes],
        "textures": list(TEXTURE_IMAGES), "depth": "camera z, float32, metres",
    }
    (tmp / "synthetic.json").write_text(json.dumps(meta, indent=2) + "\n")


def _partial_dir(out_dir: Path, config: SyntheticConfig) -> Path:
    """The hidden sibling an unfinished run of ``config`` writes into (and a later run of
    the same config resumes)."""
    digest = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode()).hexdigest()
    return out_dir.parent / f".{out_dir.name}.partial-{digest[:12]}"


def _move_into_place(tmp: Path, out_dir: Path, config: SyntheticConfig) -> None:
    """Rename the finished ``tmp`` to ``out_dir``, replacing an outdated synthetic dataset."""
    old = None
    if out_dir.exists():
        if out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        else:
            old = out_dir.with_name(f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}")
            os.rename(out_dir, old)
    try:
        os.rename(tmp, out_dir)
    except OSError:
        if old is None and is_complete(out_dir, config):  # a concurrent run finished first
            shutil.rmtree(tmp, ignore_errors=True)
            return
        if old is not None and not out_dir.exists():
            os.rename(old, out_dir)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def generate(out_dir: str | os.PathLike,
             config: SyntheticConfig = SyntheticConfig(), workers: int = 1) -> Path:
    """Write the synthetic dataset of ``config`` to ``out_dir`` (see :mod:`stdloc.data.synthetic`).

    The files are written into a hidden sibling directory (``.NAME.partial-<config digest>``)
    that is renamed into place at the end, so an interrupted run never leaves a half-written
    ``out_dir``; running again with the same config resumes it, rendering only the views it
    had not written (the files are the same as an uninterrupted run's). If ``out_dir``
    already holds a complete dataset of the same config it is returned untouched; a synthetic
    dataset of another config (or format version) is replaced; any other non-empty ``out_dir``
    raises ``FileExistsError``.

    Args:
        workers: processes rendering the views (each builds the room once; the files do not
            depend on it).

    Returns:
        ``out_dir`` as an absolute path.
    """
    out_dir = Path(out_dir).absolute()
    if is_complete(out_dir, config):
        logger.info("synthetic dataset %s is complete for this config; reusing it", out_dir)
        return out_dir
    if (out_dir.exists() and not (out_dir / "synthetic.json").is_file()
            and (not out_dir.is_dir() or any(out_dir.iterdir()))):
        raise FileExistsError(f"{out_dir} exists and is not a stdloc synthetic dataset; "
                              "refusing to overwrite it")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = _partial_dir(out_dir, config)
    stale = sorted(p for p in out_dir.parent.glob(f".{out_dir.name}.*")
                   if p != tmp and (".tmp-" in p.name or ".partial-" in p.name))
    if stale:
        logger.warning("ignoring leftover directories of interrupted runs of other configs: "
                       "%s", ", ".join(str(s) for s in stale))
    logger.info("generating synthetic dataset %s (%d train + %d test views at %dx%d)%s",
                out_dir, config.num_train, config.num_test, config.width, config.height,
                " from an interrupted run" if tmp.exists() else "")
    tmp.mkdir(exist_ok=True)
    _write_dataset(tmp, out_dir, config, workers)
    _move_into_place(tmp, out_dir, config)
    return out_dir


def load_synthetic(root: str | os.PathLike) -> Scene:
    """Read a dataset written by :func:`generate` (frames with depth paths, points, splits).

    ``Scene.info["synthetic"]`` holds the parsed ``synthetic.json``.
    """
    root = Path(root)
    meta_path = root / "synthetic.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"not a complete synthetic dataset: {meta_path} is missing")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{meta_path}: expected format {FORMAT_NAME!r} version {FORMAT_VERSION}, "
                         f"got {meta.get('format')!r} version {meta.get('version')!r}")
    scene = read_colmap(root)
    return Scene(scene.root, scene.frames, scene.points, {**scene.info, "synthetic": meta})
