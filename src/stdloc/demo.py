"""``stdloc demo``: build the embedded synthetic room and run the whole pipeline on it.

Stages, each writing under ``OUTPUT/`` and skipped on a rerun when its artefact is complete
(``--force`` rebuilds everything):

1. ``data/``: the synthetic room (60 mapping views, 20 queries at 160x120, GT depth).
2. a render check: Gaussians initialised on the SfM points, rendered with the chosen backend
   and compared with the pure-torch reference.
3. ``map/``: the three mapping stages (:func:`stdloc.mapping.pipeline.build_map`, the
   default preset, ``cpu-fast``).
4. ``evaluation/``: every query localized (:mod:`stdloc.evaluate`): the sparse stage, the
   photo refinement, the dense stage where the refinement failed.
5. ``report/``: ``report.html`` and its PNGs
   (:func:`stdloc.report.evaluation.write_evaluation_report`).

The result is ``OUTPUT/summary.json``: ``dataset``, ``render``, ``mapping``
(``query_psnr_db``, ``query_feature_cosine``, ``num_gaussians``, ``train_seconds``, ...),
``localization`` (the ``summary.json`` of ``stdloc evaluate``), ``report`` and ``config``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from stdloc.atomic import atomic_write_text
from stdloc.data.frames import Scene
from stdloc.data.synthetic import SyntheticConfig, generate, is_complete, load_synthetic
from stdloc.device import resolve_device
from stdloc.evaluate import RECALL_THRESHOLDS, evaluate_queries, write_evaluation
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import project_points
from stdloc.jsonio import jsonable
from stdloc.localize import DENSE_INDOOR, Localizer, LocalizerConfig
from stdloc.localize.localizer import load_image
from stdloc.mapdir import load_map
from stdloc.mapping.config import DEFAULT_PRESET
from stdloc.mapping.losses import psnr
from stdloc.mapping.pipeline import build_map
from stdloc.progress import progress_bar
from stdloc.render import render
from stdloc.report.evaluation import write_evaluation_report

__all__ = ["DemoConfig", "check_dataset", "format_table", "run_demo"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    """What ``stdloc demo`` builds.

    Attributes:
        output: output folder.
        force: rebuild every stage even if its artefact exists.
        backend: render backend (``auto`` picks the native kernel on CPU, gsplat on CUDA).
        synthetic: the synthetic room (defaults: 160x120, 60 mapping views, 20 queries).
        preset: mapping preset (:data:`stdloc.mapping.pipeline.MAP_PRESETS`).
        dense_iterations: dense iterations per query (paper, indoor: 4; here 1 at a fine
            side of 320, which measured better than 4 at the images' own 160: dense median
            0.64 cm / 0.20 deg against 1.19 cm / 0.30 deg).
        fine_longest_edge: fine resolution of the dense stage (the 160x120 queries are
            upsampled to it).
        seed: seed for everything random in the demo itself.
        progress: show progress bars.
        device: ``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``
            (:func:`stdloc.device.resolve_device`).
    """

    output: Path = Path("stdloc_demo")
    force: bool = False
    backend: str = "auto"
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    preset: str = DEFAULT_PRESET
    dense_iterations: int = 1
    fine_longest_edge: int = 320
    seed: int = 0
    progress: bool = True
    device: str = "auto"


def check_dataset(scene: Scene, max_frames: int = 10) -> dict:
    """Check that the COLMAP points agree with the ground-truth depth maps.

    Projects the points into up to ``max_frames`` frames and compares their camera depth with
    the depth map at the pixel they land on (unoccluded points agree to a few millimetres).

    Returns:
        ``{"frames_checked", "points_compared", "depth_agreement"}``: the fraction of
        projected points within 1 cm of the depth map (occluded ones count as disagreeing).
    """
    xyz = scene.points.xyz
    agree, total = 0, 0
    frames = [f for f in scene.frames if f.depth_path is not None][:max_frames]
    for frame in frames:
        cam = frame.camera
        depth = np.load(frame.depth_path)
        uv, z = project_points(xyz, cam.K, cam.w2c)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height)
        px = np.floor(uv[inside]).astype(int)
        d = depth[px[:, 1], px[:, 0]]
        agree += int((np.abs(d - z[inside]) < 0.01).sum())
        total += int(inside.sum())
    return {"frames_checked": len(frames), "points_compared": total,
            "depth_agreement": agree / max(total, 1)}


def _render_stage(scene: Scene, config: DemoConfig, out_dir: Path) -> dict:
    """Render the queries from Gaussians initialised on the COLMAP points; time the backends."""
    gen = torch.Generator().manual_seed(config.seed)
    device = resolve_device(config.device)
    gaussians = FeatureGaussians.from_point_cloud(scene.points, feature_dim=64,
                                                  init_opacity=0.8, seed=config.seed
                                                  ).to(device)
    queries = scene.split("test")
    times, psnrs, previews = [], [], []
    for i, frame in enumerate(progress_bar(queries, desc="render queries", unit="view")):
        t0 = time.perf_counter()
        with torch.no_grad():
            out = render(gaussians, frame.camera, backend=config.backend)
        times.append(time.perf_counter() - t0)
        image = load_image(frame.image_path).to(device)
        psnrs.append(float(psnr(out.rgb.clamp(0, 1), image)))
        if i < 3:
            depth = out.depth / max(float(out.depth.max()), 1e-6)
            previews.append(torch.cat([image, out.rgb.clamp(0, 1),
                                       depth[..., None].expand(-1, -1, 3)], 1))
    # parity of the chosen backend with the pure-torch reference on one view
    probe = queries[int(torch.randint(len(queries), (1,), generator=gen))]
    with torch.no_grad():
        ref = render(gaussians, probe.camera, backend="torch")
        got = render(gaussians, probe.camera, backend=config.backend)
    preview_path = out_dir / "render_preview.png"
    grid = (torch.cat(previews, 0).cpu().numpy() * 255).round().astype(np.uint8)
    Image.fromarray(grid).save(preview_path)
    return {
        "backend": got.backend,
        "num_gaussians": len(gaussians),
        "median_render_ms": 1000 * float(np.median(times[1:] if len(times) > 1 else times)),
        "init_query_psnr_db": float(np.mean(psnrs)),
        "max_abs_diff_vs_torch": float(max((ref.rgb - got.rgb).abs().max(),
                                           (ref.features - got.features).abs().max())),
        "preview": str(preview_path),
    }


def _mapping_stage(scene: Scene, config: DemoConfig, map_dir: Path) -> dict:
    """Build (or reuse) the map; its quality metrics from map.json."""
    t0 = time.perf_counter()
    build_map(scene, map_dir, config.preset, progress=config.progress,
              device=resolve_device(config.device))
    loaded = load_map(map_dir, load_gaussians=False)
    gs = loaded.stage("gaussians")["metrics"]
    lm, det = loaded.stage("landmarks"), loaded.stage("detector")
    return {
        "path": str(map_dir),
        "query_psnr_db": gs["query_psnr"],
        "query_feature_cosine": gs["query_feature_cosine"],
        "num_gaussians": gs["num_gaussians"],
        "train_seconds": gs["train_seconds"],
        "steps": gs["steps"],
        "num_landmarks": lm["num_landmarks"],
        "landmark_seconds": lm["metrics"]["seconds"],
        "detector_seconds": det["metrics"]["seconds"] if det is not None else 0.0,
        "this_run_seconds": time.perf_counter() - t0,
    }


def _localizer(config: DemoConfig, map_dir: Path) -> Localizer:
    dense = dataclasses.replace(DENSE_INDOOR, iterations=config.dense_iterations,
                                fine_longest_edge=config.fine_longest_edge)
    return Localizer.from_map(map_dir, LocalizerConfig(dense=dense, upsample_fine=True,
                                                       max_fine_factor=None),
                              device=resolve_device(config.device))


def run_demo(config: DemoConfig = DemoConfig()) -> dict:
    """Run the demo; returns (and writes to ``OUTPUT/summary.json``) its summary."""
    out_dir = Path(config.output).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    data_dir, map_dir = out_dir / "data", out_dir / "map"
    if config.force or not is_complete(data_dir, config.synthetic):
        log.info("generating the synthetic room into %s", data_dir)
        _regenerate(data_dir, map_dir, config)
    else:
        log.info("reusing the synthetic room in %s", data_dir)
    scene = load_synthetic(data_dir)
    summary = {
        "dataset": {"path": str(data_dir), "num_train": len(scene.split("train")),
                    "num_test": len(scene.split("test")), "num_points": len(scene.points),
                    "resolution": [config.synthetic.width, config.synthetic.height],
                    **check_dataset(scene)},
        "render": _render_stage(scene, config, out_dir),
        "mapping": _mapping_stage(scene, config, map_dir),
    }
    localizer = _localizer(config, map_dir)
    queries = scene.split("test")
    rows, loc_summary = evaluate_queries(localizer, queries, progress=config.progress)
    write_evaluation(out_dir / "evaluation", rows, loc_summary)
    summary["localization"] = loc_summary
    summary["report"] = str(write_evaluation_report(
        out_dir / "report", rows, loc_summary, scene.split("train"), queries, localizer,
        title="stdloc demo", intro=_report_intro(summary["mapping"], loc_summary)))
    summary["config"] = asdict(config)  # cleaned with the summary below
    atomic_write_text(out_dir / "summary.json", json.dumps(jsonable(summary), indent=2))
    log.info("summary written to %s", out_dir / "summary.json")
    return summary


def _report_intro(mapping: dict, localization: dict) -> str:
    """The report's first paragraph: the map and how many queries it localized."""
    return (f"Synthetic room: {mapping['num_gaussians']} Feature Gaussians (query PSNR "
            f"{mapping['query_psnr_db']:.2f} dB, feature cosine "
            f"{mapping['query_feature_cosine']:.3f}), {mapping['num_landmarks']} landmarks; "
            f"{localization['num_queries']} queries localized (sparse stage, then the photo "
            f"refinement; the dense stage where it failed).")


def format_table(summary: dict) -> str:
    """The demo's result table: errors, recalls and per-stage milliseconds of both stages."""
    loc = summary["localization"]
    lines = [f"{'stage':<8}{'median t (cm)':>15}{'median R (deg)':>16}"
             + "".join(f"{k:>11}" for k in RECALL_THRESHOLDS)]
    for stage in ("sparse", "dense"):
        if stage not in loc:
            continue
        s = loc[stage]
        t, r = s["median_translation_error"], s["median_rotation_error_deg"]
        label = "final" if stage == "dense" else stage  # after the refinement stages
        lines.append(f"{label:<8}{100 * t:>15.2f}{r:>16.3f}"
                     + "".join(f"{100 * s['recall'][k]:>10.1f}%" for k in RECALL_THRESHOLDS))
    lines.append("median ms: " + ", ".join(f"{k} {v:.1f}" for k, v in loc["timing_ms"].items()))
    m = summary["mapping"]
    lines.append(f"map: {m['num_gaussians']} Gaussians, query PSNR {m['query_psnr_db']:.2f} dB, "
                 f"feature cosine {m['query_feature_cosine']:.3f}, {m['num_landmarks']} "
                 f"landmarks; report: {summary['report']}")
    return "\n".join(lines)


def _regenerate(data_dir: Path, map_dir: Path, config: DemoConfig) -> None:
    """Remove a previous synthetic room and its map and generate the room again."""
    import shutil

    for d in (data_dir, map_dir):
        if d.exists():
            shutil.rmtree(d)
    generate(data_dir, config.synthetic)
