"""One entry point for every dataset format: :func:`detect_format` and :func:`load_dataset`.

========== =============================================== ====================================
format     recognised by                                   reader
========== =============================================== ====================================
synthetic  ``synthetic.json``                              :func:`~.synthetic.load_synthetic`
blender    ``transforms_train.json`` or ``transforms.json`` :func:`~.blender.read_blender`
cambridge  ``dataset_train.txt`` and ``dataset_test.txt``  :func:`~.cambridge.read_cambridge`
7scenes    ``TrainSplit.txt`` and ``TestSplit.txt``        :func:`~.sevenscenes.read_7scenes`
colmap     a model in ``sparse/0``, ``sparse`` or the root  :func:`~.colmap.read_colmap`
========== =============================================== ====================================

(checked in this order). :func:`load_dataset` then applies the optional preprocessing of
:mod:`stdloc.data.preprocess`: CLAHE (images written to ``cache_dir/clahe``) and masks.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

from stdloc.data.colmap import find_model_dir
from stdloc.data.frames import Scene
from stdloc.data.summary import log_scene
from stdloc.paths import derived_cache_dir

__all__ = ["FORMATS", "detect_format", "load_dataset"]

logger = logging.getLogger(__name__)

#: The dataset formats :func:`load_dataset` reads.
FORMATS = ("colmap", "7scenes", "cambridge", "blender", "synthetic")

_MARKERS: tuple[tuple[str, tuple[tuple[str, ...], ...]], ...] = (
    ("synthetic", (("synthetic.json",),)),
    ("blender", (("transforms_train.json",), ("transforms.json",))),
    ("cambridge", (("dataset_train.txt", "dataset_test.txt"),)),
    ("7scenes", (("TrainSplit.txt", "TestSplit.txt"),)),
)


def detect_format(path: str | os.PathLike) -> str:
    """The format of the dataset folder ``path`` (one of :data:`FORMATS`).

    Raises:
        FileNotFoundError: ``path`` is not a folder, or nothing was recognised (the message
            lists every file looked for).
    """
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    for fmt, alternatives in _MARKERS:
        if any(all((root / f).is_file() for f in files) for files in alternatives):
            return fmt
    try:
        find_model_dir(root)
        return "colmap"
    except FileNotFoundError:
        pass
    looked = [f"{fmt}: " + " or ".join(" + ".join(files) for files in alts)
              for fmt, alts in _MARKERS]
    looked.append("colmap: cameras/images/points3D (.bin or .txt) in sparse/0, sparse or the "
                  "folder itself")
    raise FileNotFoundError(f"cannot tell the dataset format of {root}; looked for "
                            + "; ".join(looked))


def load_dataset(
    path: str | os.PathLike,
    format: str = "auto",
    *,
    masks_dir: str | os.PathLike | None = None,
    clahe: bool = False,
    undistort_dir: str | os.PathLike | None = None,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    cache_dir: str | os.PathLike | None = None,
) -> Scene:
    """Read any supported dataset into a :class:`Scene`, with optional preprocessing.

    Args:
        path: the dataset folder (for 7-Scenes and Cambridge: one scene).
        format: one of :data:`FORMATS`, or ``"auto"`` (:func:`detect_format`).
        masks_dir: folder of validity masks (white = valid); sets ``Frame.mask_path``
            (:func:`~stdloc.data.preprocess.attach_masks`). Masks must match the images the
            frames finally point to (undistorted ones when undistorting).
        clahe: equalise every image's luminance with CLAHE (written to ``cache_dir/clahe``).
        undistort_dir: undistortion output for distorted cameras (COLMAP, 7-Scenes, Cambridge);
            without it distorted cameras are an error.
        background: RGB in [0, 1] for compositing RGBA images (Blender/nerfstudio).
        cache_dir: folder for derived images (default: a folder of this dataset in the user
            cache, :func:`stdloc.paths.derived_cache_dir`; the dataset folder is only read).

    Returns:
        The scene; ``info["format"]`` names the format, ``info["preprocess"]`` what was applied.
    """
    from stdloc.data.blender import read_blender
    from stdloc.data.cambridge import read_cambridge
    from stdloc.data.colmap import read_colmap
    from stdloc.data.preprocess import apply_clahe, attach_masks
    from stdloc.data.sevenscenes import read_7scenes
    from stdloc.data.synthetic import load_synthetic

    root = Path(path).absolute()
    fmt = detect_format(root) if format == "auto" else format
    if fmt not in FORMATS:
        raise ValueError(f"unknown dataset format {format!r}; expected 'auto' or one of "
                         f"{', '.join(FORMATS)}")
    cache = Path(cache_dir).absolute() if cache_dir is not None else derived_cache_dir(root)
    if fmt == "synthetic":
        if undistort_dir is not None:
            logger.info("synthetic datasets have no distortion; undistort_dir is not used")
        scene = load_synthetic(root)
    elif fmt == "blender":
        scene = read_blender(root, background=background, cache_dir=cache)
    elif fmt == "cambridge":
        scene = read_cambridge(root, undistort_dir=undistort_dir)
    elif fmt == "7scenes":
        scene = read_7scenes(root, undistort_dir=undistort_dir)
    else:
        scene = read_colmap(root, undistort_dir=undistort_dir)
    if not scene.frames:
        raise ValueError(f"the {fmt} dataset {root} has no frames")
    frames = scene.frames
    applied = []
    if clahe:
        frames = apply_clahe(frames, cache / "clahe")
        applied.append("clahe")
    if masks_dir is not None:
        frames = attach_masks(frames, masks_dir)
        applied.append("masks")
    info = {**scene.info, "format": fmt, "preprocess": applied,
            "masks_dir": None if masks_dir is None else str(Path(masks_dir).absolute())}
    scene = Scene(scene.root, frames, scene.points, info)
    if applied:
        log_scene(logger, scene, f"{fmt} dataset {root} after {', '.join(applied)}")
    return scene
