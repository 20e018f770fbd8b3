"""``stdloc evaluate``: localize every query with ground truth; errors, recalls, timings.

Errors follow :func:`stdloc.geometry.pose_errors`: rotation in degrees (angle of
``R_gt R_est^T``) and translation as the distance between camera centres, in the dataset's
unit (metres for the synthetic room, 7-Scenes and Cambridge). A failed query counts as
infinitely wrong: it lowers every recall and enters the medians as ``inf``.

Outputs under ``--output``: ``queries.csv`` and ``queries.json`` (one row per query: name,
success, reason, errors per stage, inliers, per-stage milliseconds) and ``summary.json``::

    {"num_queries": N,
     "sparse": {"median_translation_error", "median_rotation_error_deg", "success_rate",
                "recall": {"5m_10deg", "2m_5deg", "5cm_5deg", "2cm_2deg"}},
     "dense": {... same keys ...},   # the final poses, when the dense stage or the photo
                                     # refinement ran
     "timing_ms": {"feature_extraction", "detector", "sparse_matching", "sparse_pnp",
                   "rasterization", "dense_matching", "dense_pnp", "photo_refinement",
                   "verification", "routing", "total"}}   # medians; "routing": a chunked
                                                           # map's only

With a scene radius (``--scene-radius``, default :func:`scene_radius` of the map's Gaussian
centres) each stage also has ``recall_relative`` at :data:`RELATIVE_THRESHOLDS` and the
summary its ``scene_radius``. A pose the verification (:mod:`stdloc.localize.verify`)
rejected counts as a failure in both stages; every row has its ``confidence`` and
``verification_margin``.

**No lost work**: with a ``journal`` (``stdloc evaluate`` writes ``OUTPUT/queries.jsonl``),
each row is appended and flushed as soon as its query is done, so an interrupted run keeps
what it did; a rerun with the same journal reuses those rows and localizes only the missing
queries (a journal of another map or configuration is refused). A query whose image cannot
be read or decoded becomes a failed row with its reason, not the end of the run.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.atomic import atomic_write_text
from stdloc.data.frames import Frame
from stdloc.geometry import pose_errors, rotmat_to_quat, scene_radius
from stdloc.jsonio import jsonable
from stdloc.localize.localizer import TIMING_KEYS, LocalizationResult, Localizer
from stdloc.localize.timing import DENSE_TIMING_KEYS
from stdloc.progress import progress_bar

__all__ = ["Journal", "RECALL_THRESHOLDS", "RELATIVE_THRESHOLDS", "evaluate_queries",
           "evaluate_rows", "localize_row", "pose_lines", "recall_curve",
           "scene_radius", "stage_summary", "summarize", "write_evaluation", "write_json"]

logger = logging.getLogger(__name__)

#: name -> (translation threshold in the dataset's unit, rotation threshold in degrees)
RECALL_THRESHOLDS: dict[str, tuple[float, float]] = {
    "5m_10deg": (5.0, 10.0),
    "2m_5deg": (2.0, 5.0),
    "5cm_5deg": (0.05, 5.0),
    "2cm_2deg": (0.02, 2.0),
}


#: name -> (translation threshold as a fraction of the scene radius, rotation in degrees):
#: thresholds that mean the same on a 10 cm object and a 50 m facade.
RELATIVE_THRESHOLDS: dict[str, tuple[float, float]] = {
    "1pct_1deg": (0.01, 1.0),
    "2pct_2deg": (0.02, 2.0),
    "5pct_5deg": (0.05, 5.0),
}


def _errors(w2c: np.ndarray | None, gt: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation) or (inf, inf) for no pose."""
    if w2c is None:
        return math.inf, math.inf
    return pose_errors(w2c, gt)


def stage_summary(rot_deg: Sequence[float], trans: Sequence[float],
                  success: Sequence[bool], radius: float | None = None) -> dict[str, Any]:
    """Medians, success rate, the recalls of :data:`RECALL_THRESHOLDS` and, given the scene
    radius, those of :data:`RELATIVE_THRESHOLDS` (``recall_relative``)."""
    r, t = np.asarray(rot_deg, float), np.asarray(trans, float)
    n = max(len(r), 1)
    med = (lambda x: float(np.median(x)) if len(x) else None)  # noqa: E731
    out = {
        "median_translation_error": med(t),
        "median_rotation_error_deg": med(r),
        "success_rate": float(np.sum(success)) / n,
        "recall": {name: float(np.sum((t <= tt) & (r <= rr))) / n
                   for name, (tt, rr) in RECALL_THRESHOLDS.items()},
    }
    if radius is not None and math.isfinite(radius) and radius > 0:
        out["recall_relative"] = {name: float(np.sum((t <= f * radius) & (r <= rr))) / n
                                  for name, (f, rr) in RELATIVE_THRESHOLDS.items()}
    return out


def recall_curve(rot_deg: Sequence[float], trans: Sequence[float],
                 trans_thresholds: np.ndarray, rot_thresholds: np.ndarray) -> np.ndarray:
    """Recall at paired thresholds ``(trans_thresholds[i], rot_thresholds[i])``. -> # [T]"""
    r, t = np.asarray(rot_deg, float)[None], np.asarray(trans, float)[None]
    ok = (t <= trans_thresholds[:, None]) & (r <= rot_thresholds[:, None])
    return ok.mean(axis=1) if r.size else np.zeros(len(trans_thresholds))


def _row(frame: Frame, result: LocalizationResult) -> dict[str, Any]:
    gt = frame.camera.w2c
    # a pose the verification rejected is no answer: it counts as a failure in every stage
    sp = result.sparse
    rs, ts = _errors(result.sparse_w2c if result.success else None, gt)
    ver = result.verification
    row: dict[str, Any] = {"name": frame.name, "success": result.success,
                           "reason": result.reason, "confidence": result.confidence,
                           "verification_margin": ver.margin if ver is not None else math.nan,
                           "verification_coverage": (ver.coverage if ver is not None
                                                     else math.nan),
                           "verification_turns": ver.turns if ver is not None else 0,
                           "sparse_rotation_error_deg": rs, "sparse_translation_error": ts,
                           "sparse_inliers": sp.pose.num_inliers if sp is not None else 0,
                           "sparse_matches": int(len(sp.match_landmarks)) if sp is not None
                           else 0}
    if result.dense is not None or result.success:
        rd, td = _errors(result.w2c, gt)
        row.update({"dense_rotation_error_deg": rd, "dense_translation_error": td,
                    "dense_refined": bool((result.dense is not None and result.dense.refined)
                                          or (result.photo is not None
                                              and result.photo.success)),
                    "dense_inliers": result.dense.num_inliers if result.dense else 0,
                    "dense_reason": result.dense.reason if result.dense else ""})
    if result.photo is not None:
        row.update({"photo_refined": result.photo.success,
                    "photo_inliers": result.photo.num_inliers,
                    "photo_retrieval": result.photo.retrieval,
                    "photo_reason": result.photo.reason})
    if result.chunk is not None:
        row["chunk"] = result.chunk
    row["pose"] = _pose7(result.w2c) if result.success else None
    row.update({f"ms_{k}": result.timing_ms.get(k, 0.0) for k in TIMING_KEYS})
    return row


def _pose7(w2c: np.ndarray) -> list[float]:
    """``[qw, qx, qy, qz, tx, ty, tz]`` of a world-to-camera pose."""
    w2c = np.asarray(w2c, dtype=np.float64)
    return [*rotmat_to_quat(w2c[:3, :3]).tolist(), *w2c[:3, 3].tolist()]


def _failed_row(frame: Frame, reason: str) -> dict[str, Any]:
    """The row of a query that could not be processed at all (e.g. an unreadable image)."""
    row: dict[str, Any] = {"name": frame.name, "success": False, "reason": reason,
                           "confidence": 0.0, "verification_margin": math.nan,
                           "verification_coverage": math.nan, "verification_turns": 0,
                           "sparse_rotation_error_deg": math.inf,
                           "sparse_translation_error": math.inf, "sparse_inliers": 0,
                           "sparse_matches": 0}
    row["pose"] = None
    row.update({f"ms_{k}": 0.0 for k in TIMING_KEYS})
    return row


def localize_row(localizer: Localizer, frame: Frame) -> dict[str, Any]:
    """Localize one query; an unreadable or undecodable image is a failed row."""
    try:
        result = localizer.localize(frame.image_path, frame.camera)
    except (OSError, SyntaxError) as err:  # PIL: missing, truncated or corrupt files
        logger.warning("%s: cannot read the query image (%s)", frame.image_path, err)
        return _failed_row(frame, f"unreadable query image: {type(err).__name__}: {err}")
    return _row(frame, result)


class Journal:
    """Rows appended to a JSON-lines file as they are made, for resuming (module docstring).

    The first line records ``key`` (what the rows depend on: map, configuration); a journal
    with another key is refused. A torn last line (the run was killed while writing it) is
    dropped.
    """

    def __init__(self, path: str | os.PathLike[str], key: Mapping[str, Any]) -> None:
        self.path = Path(path)
        self.key = jsonable(dict(key))
        self.rows: dict[str, dict[str, Any]] = {}
        if self.path.exists():
            self._load()
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._append({"journal": "stdloc-evaluate", "key": self.key})

    def _load(self) -> None:
        lines = self.path.read_text(encoding="utf-8").splitlines()
        try:
            head = json.loads(lines[0]) if lines else {}
        except json.JSONDecodeError:
            head = {}
        if head.get("journal") != "stdloc-evaluate":
            raise ValueError(f"{self.path}: not an stdloc evaluation journal; remove it or "
                             "choose another --output")
        if head.get("key") != self.key:
            raise ValueError(f"{self.path}: this journal belongs to another map or "
                             f"configuration ({head.get('key')} != {self.key}); remove it or "
                             "choose another --output")
        good = 1
        for i, line in enumerate(lines[1:], 2):
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                if i == len(lines):  # torn last line of an interrupted run
                    logger.warning("%s:%d: dropping a partly written row", self.path, i)
                    break
                raise ValueError(f"{self.path}:{i}: not a JSON row") from None
            self.rows[row["name"]] = _unjson(row)
            good = i
        if good < len(lines):  # rewrite without the torn line before appending
            atomic_write_text(self.path, "\n".join(lines[:good]) + "\n")
        logger.info("%s: resuming, %d queries already localized", self.path, len(self.rows))

    def _append(self, obj: dict[str, Any]) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(jsonable(obj)) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def add(self, row: dict[str, Any]) -> None:
        """Record one finished row (durably, before returning)."""
        self._append(row)
        self.rows[row["name"]] = row


def _unjson(row: dict[str, Any]) -> dict[str, Any]:
    """A journal row back to a result row: null errors were infinite, null margins NaN."""
    out = dict(row)
    for k, v in row.items():
        if v is None and (k.endswith("_error") or k.endswith("_error_deg")):
            out[k] = math.inf
        elif v is None and k.startswith("verification_"):
            out[k] = math.nan
    return out


def refines(localizer: Localizer) -> bool:
    """Whether ``localizer`` refines the sparse pose (a dense stage, or the photo refinement
    on a map with photos): its summaries then have the final poses' ``dense`` block."""
    return localizer.config.dense is not None or localizer.photos_enabled


def evaluate_queries(localizer: Localizer, frames: Sequence[Frame], progress: bool = True,
                     radius: float | None = None, *, dense: bool | None = None,
                     journal: Journal | None = None
                     ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Localize ``frames`` (with GT poses); per-query rows and the summary dict.

    ``radius``: the scene radius of the relative recalls (default: :func:`scene_radius` of
    the map's Gaussian centres). ``dense``: summarise the final poses as the ``dense`` block
    (default: whether ``localizer.config.dense`` is set, or the photo refinement is on and
    the map has photos). Other localizers with the same ``localize(image_path,
    camera) -> LocalizationResult`` (e.g. :mod:`stdloc.baselines`) pass both. ``journal``:
    reuse its rows and record new ones as they are made (module docstring).
    """
    if radius is None:
        radius = localizer.scene_radius
    if dense is None:
        dense = refines(localizer)
    return evaluate_rows(frames, lambda todo: (localize_row(localizer, f) for f in todo),
                         radius, dense, journal=journal, progress=progress)


def evaluate_rows(frames: Sequence[Frame],
                  localize_rows: Callable[[list[Frame]], Iterable[dict[str, Any]]],
                  radius: float | None, dense: bool, *, journal: Journal | None = None,
                  progress: bool = True) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The rows and summary of ``frames``, made by ``localize_rows(frames_to_do)``.

    ``localize_rows`` yields one row (:func:`localize_row`) per frame it is given, in any
    order (rows are matched by name): a loop in this process, or batches on workers
    (:mod:`stdloc.ray_engine`). Rows already in ``journal`` are reused and each new row is
    recorded there as it arrives.
    """
    done = {} if journal is None else journal.rows
    todo = [f for f in frames if f.name not in done]
    if journal is not None and len(todo) < len(frames):
        logger.info("%d of %d queries reused from %s", len(frames) - len(todo), len(frames),
                    journal.path)
    fresh: dict[str, dict[str, Any]] = {}
    rows_in = localize_rows(todo) if todo else ()
    for row in progress_bar(rows_in, total=len(todo), desc="localize", unit="query",
                    enabled=progress):
        fresh[row["name"]] = row
        if journal is not None:
            journal.add(row)
    missing = [f.name for f in todo if f.name not in fresh]
    if missing:
        raise RuntimeError(f"no result for {len(missing)} queries: {missing[:5]}")
    rows = [done[f.name] if f.name in done else fresh[f.name] for f in frames]
    return rows, summarize(rows, dense=dense, radius=radius)


def pose_lines(poses: Mapping[str, np.ndarray]) -> str:
    """``name qw qx qy qz tx ty tz`` lines (world-to-camera, COLMAP convention), the format
    of the visloc pseudo-GT evaluation scripts."""
    return _pose_text((name, _pose7(w2c)) for name, w2c in poses.items())


def _pose_text(items: Iterable[tuple[str, Sequence[float]]]) -> str:
    lines = [" ".join([name, *(f"{v:.10g}" for v in pose)]) for name, pose in items]
    return "\n".join(lines) + ("\n" if lines else "")


def summarize(rows: Sequence[dict[str, Any]], dense: bool,
              radius: float | None = None) -> dict[str, Any]:
    """The ``summary.json`` dict of per-query rows (module docstring)."""
    summary: dict[str, Any] = {
        "num_queries": len(rows),
        "scene_radius": radius,
        "sparse": stage_summary([r["sparse_rotation_error_deg"] for r in rows],
                                [r["sparse_translation_error"] for r in rows],
                                [r["success"] for r in rows], radius),
    }
    if dense:
        rot = [r.get("dense_rotation_error_deg", math.inf) for r in rows]
        trans = [r.get("dense_translation_error", math.inf) for r in rows]
        summary["dense"] = stage_summary(rot, trans, [bool(r.get("dense_refined")) for r in rows],
                                         radius)
    refinement = (*DENSE_TIMING_KEYS, "photo_refinement")
    keys = TIMING_KEYS if dense else tuple(k for k in TIMING_KEYS if k not in refinement)
    if not any(r.get("chunk") for r in rows):  # routing: a chunked map's only
        keys = tuple(k for k in keys if k != "routing")
    summary["timing_ms"] = {k: float(np.median([r[f"ms_{k}"] for r in rows])) if rows else None
                            for k in keys}
    return summary


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as strict JSON (inf/NaN as null) atomically, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(jsonable(obj), indent=1))
    return path


def write_evaluation(output: str | os.PathLike[str], rows: Sequence[dict[str, Any]],
                     summary: dict[str, Any]) -> Path:
    """Write ``queries.csv``, ``queries.json``, ``summary.json`` and ``poses.txt`` (the
    localized queries, :func:`pose_lines` format) atomically; returns the folder."""
    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    fields = sorted({k for r in rows for k in r}, key=lambda k: (k != "name", k))
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    for r in rows:
        writer.writerow(r)
    atomic_write_text(out / "queries.csv", buf.getvalue())
    atomic_write_text(out / "queries.json", json.dumps(jsonable(list(rows)), indent=1))
    atomic_write_text(out / "summary.json", json.dumps(jsonable(summary), indent=2))
    atomic_write_text(out / "poses.txt", _pose_text((r["name"], r["pose"]) for r in rows
                                                    if r.get("pose") is not None))
    return out
