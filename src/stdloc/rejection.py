"""Images that must not localize against a map, and the rejection check that uses them.

A relocalizer's false positives are the failures users cannot see: a confident pose for an
image of somewhere else. :func:`negative_images` makes a seeded set of such images at a query
camera's size (uniform noise, smooth noise, blank frames of any grey, photos of other scenes,
and mirrored views of the map's own scene, which no rigid pose explains unless the scene is
near mirror-symmetric: then a mirrored view is a real view from the mirrored position, and
the verification accepts it, see docs/tuning.md);
:func:`rejection_report` localizes them and the true queries and tells how many of each were
accepted, with the verification statistics that decided it (see
:mod:`stdloc.localize.verify`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageFilter

from stdloc.cameras import Camera
from stdloc.imageio import opened
from stdloc.progress import progress_bar

__all__ = ["NEGATIVE_KINDS", "NegativeImage", "negative_images", "rejection_report"]

logger = logging.getLogger(__name__)

#: The kinds :func:`negative_images` draws from, in turn.
NEGATIVE_KINDS = ("noise", "smooth_noise", "blank", "foreign", "flipped")

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True, eq=False)
class NegativeImage:
    """One image that must fail: ``kind`` (of :data:`NEGATIVE_KINDS`), a label, the pixels."""

    kind: str
    label: str
    image: np.ndarray  # [H, W, 3] uint8


def _fit(im: Image.Image, width: int, height: int) -> np.ndarray:
    """Centre-crop to the aspect ratio, then resize. -> # [height, width, 3] uint8"""
    im = im.convert("RGB")
    w, h = im.size
    target = width / height
    if w / h > target:
        cw = round(h * target)
        im = im.crop(((w - cw) // 2, 0, (w - cw) // 2 + cw, h))
    else:
        ch = round(w / target)
        im = im.crop((0, (h - ch) // 2, w, (h - ch) // 2 + ch))
    return np.asarray(im.resize((width, height), Image.Resampling.BICUBIC), dtype=np.uint8)


def _image_files(sources: Iterable[str | Path]) -> list[Path]:
    """Image files of each source: a file, or every image below a folder (sorted)."""
    files: list[Path] = []
    for src in sources:
        src = Path(src)
        if src.is_file():
            files.append(src)
        elif src.is_dir():
            files.extend(sorted(p for p in src.rglob("*") if p.suffix.lower() in _IMAGE_SUFFIXES
                                and "mask" not in p.parent.name.lower()))
        else:
            raise FileNotFoundError(f"negative image source {src} does not exist")
    return files


def negative_images(camera: Camera, num: int, *, seed: int = 0,
                    foreign: Sequence[str | Path] = (),
                    own: Sequence[str | Path] = ()) -> list[NegativeImage]:
    """``num`` seeded images at ``camera``'s size that no pose in the map explains.

    Kinds are drawn in turn from :data:`NEGATIVE_KINDS` (``foreign`` needs photos of other
    scenes, ``flipped`` the map scene's own photos; kinds without a source are skipped).

    Args:
        camera: the query camera whose size the images take.
        num: how many images.
        seed: seed of every random choice.
        foreign: image files or folders of other scenes.
        own: image files or folders of the map's scene (mirrored left-right).
    """
    rng = np.random.default_rng(seed)
    W, H = camera.width, camera.height
    pools = {"foreign": _image_files(foreign), "flipped": _image_files(own)}
    kinds = [k for k in NEGATIVE_KINDS if k not in pools or pools[k]]
    out: list[NegativeImage] = []
    for i in range(num):
        kind = kinds[i % len(kinds)]
        if kind == "noise":
            img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            label = f"noise-{i}"
        elif kind == "smooth_noise":
            small = rng.integers(0, 256, (max(2, H // 8), max(2, W // 8), 3), dtype=np.uint8)
            blur = float(rng.uniform(0.5, 2.0))
            im = Image.fromarray(small).resize((W, H), Image.Resampling.BICUBIC)
            img = np.asarray(im.filter(ImageFilter.GaussianBlur(blur)), dtype=np.uint8)
            label = f"smooth-noise-{i}"
        elif kind == "blank":
            img = np.full((H, W, 3), rng.integers(0, 256, 3, dtype=np.uint8), dtype=np.uint8)
            label = f"blank-{i}"
        else:
            path = pools[kind][int(rng.integers(len(pools[kind])))]
            with opened(path) as im:
                img = _fit(im, W, H)
            if kind == "flipped":
                img = np.ascontiguousarray(img[:, ::-1])
            label = f"{kind}:{path.name}"
        out.append(NegativeImage(kind, label, img))
    return out


def rejection_report(localizer: Any, negatives: Sequence[NegativeImage], camera: Camera,
                     positives: Sequence[Any] = (), progress: bool = False) -> dict[str, Any]:
    """Localize negatives (must fail) and positive frames (should succeed).

    Args:
        localizer: a :class:`stdloc.localize.Localizer`.
        negatives: from :func:`negative_images`, at ``camera``'s size.
        camera: their camera.
        positives: query frames of the map's scene (``image_path``, ``camera``).
        progress: show a progress bar.

    Returns:
        ``{"negatives": {"num", "accepted", "accepted_labels", "by_kind", "max_margin"},
        "positives": {"num", "accepted", "min_margin", "margins"}, "rows": [...]}``.
    """
    rows = []
    items = [("negative", n.kind, n.label, n.image, camera) for n in negatives]
    items += [("positive", "query", f.name, f.image_path, f.camera) for f in positives]
    for role, kind, label, image, cam in progress_bar(items, desc="rejection", enabled=progress):
        r = localizer.localize(image, cam)
        v = r.verification
        rows.append({"role": role, "kind": kind, "label": label, "success": r.success,
                     "reason": r.reason, "confidence": r.confidence,
                     "margin": None if v is None else v.margin,
                     "coverage": None if v is None else v.coverage,
                     "sparse_inliers": r.sparse.pose.num_inliers if r.sparse else 0,
                     "unseen": r.photo is not None and r.photo.unseen,
                     "turns": None if v is None else v.turns,
                     "ms": r.timing_ms.get("total", 0.0)})

    def margins(role: str) -> list[float]:
        return [r["margin"] for r in rows if r["role"] == role and r["margin"] is not None
                and np.isfinite(r["margin"])]

    neg = [r for r in rows if r["role"] == "negative"]
    pos = [r for r in rows if r["role"] == "positive"]
    by_kind = {k: {"num": sum(r["kind"] == k for r in neg),
                   "accepted": sum(r["kind"] == k and r["success"] for r in neg)}
               for k in sorted({r["kind"] for r in neg})}
    neg_m, pos_m = margins("negative"), margins("positive")
    return {
        "negatives": {"num": len(neg), "accepted": sum(r["success"] for r in neg),
                      "accepted_labels": [r["label"] for r in neg if r["success"]],
                      "by_kind": by_kind, "max_margin": max(neg_m) if neg_m else None,
                      "margins": neg_m},
        "positives": {"num": len(pos), "accepted": sum(r["success"] for r in pos),
                      "min_margin": min(pos_m) if pos_m else None, "margins": pos_m},
        "rows": rows,
    }
