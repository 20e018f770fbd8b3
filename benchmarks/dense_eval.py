"""Dense-stage evaluation on a trained map: refine perturbed ground-truth poses of the queries.

For every query of a split, the query image is resized to the fine resolution (longest side
``--fine-longest-edge``; upsampled when that exceeds the image's own size), its dense features
are extracted with the map's extractor, the ground-truth pose is perturbed by a seeded random
rotation and translation (the sparse stage's typical error), and
:func:`stdloc.localize.dense.refine_dense` refines it. Run::

    OMP_NUM_THREADS=2 python benchmarks/dense_eval.py --map MAP_DIR --data DATA_DIR \\
        --fine-longest-edge 160 --iterations 4 --json outputs/dense_eval.json

Prints one row per query (errors before / after, matches, inliers, milliseconds) and a
summary (median errors, recall at 2 cm / 2 deg and 5 cm / 5 deg, per-stage median
milliseconds); the JSON holds the same plus the configuration and the machine. ``--set
KEY=VALUE`` overrides a :class:`~stdloc.localize.dense.DenseConfig` field (``VALUE`` parsed as
JSON, else a string; ``ransac.KEY`` for the nested RANSAC settings).

Timings (wall-clock milliseconds): ``extract`` is the fine feature extraction, ``raster`` /
``match`` / ``pnp`` are the dense stage's (summed over iterations), ``dense`` is the whole
:func:`refine_dense` call and ``total`` adds ``extract`` (the sparse stage is not included);
``total_cpu`` is the process CPU time of the same (all threads), which other processes on a
shared machine inflate far less than the wall time (with ``--threads 1`` it approximates the
single-thread latency of an idle machine). Per-query timings are for one run after
``--warmup`` untimed warm-up refinements. Check ``uptime`` before timing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.data import load_dataset
from stdloc.features import create_extractor
from stdloc.geometry import perturb_pose, pose_errors
from stdloc.localize.dense import DENSE_PRESETS, DenseConfig, DenseResult, refine_dense
from stdloc.localize.query import load_image
from stdloc.mapdir import load_map
from stdloc.tensor_ops import resize_image

STAGES = ("extract", "raster", "match", "pnp", "dense", "total", "total_cpu")
THRESHOLDS = ((0.02, 2.0), (0.05, 5.0))  # (metres, degrees)


@dataclass(frozen=True, eq=False)
class Query:
    """One query prepared for the dense stage."""

    name: str
    camera: Camera  # fine resolution, GT pose
    features: torch.Tensor  # [D, H, W]
    init_w2c: np.ndarray  # [4, 4], perturbed GT
    extract_ms: float
    extract_cpu_ms: float


def resize(image: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """The localizer's antialiased bicubic resize, for [3, H, W] images."""
    return resize_image(image.permute(1, 2, 0), width, height).permute(2, 0, 1)


def _range(values: list[float]) -> tuple[float, float]:
    if len(values) not in (1, 2):
        raise argparse.ArgumentTypeError("give one value or a range LOW HIGH")
    return (values[0], values[-1])


def prepare_queries(data_dir: str, extractor: torch.nn.Module, fine_longest_edge: int,
                    perturb_cm: tuple[float, float], perturb_deg: tuple[float, float],
                    seeds: tuple[int, ...] = (0,), split: str = "test",
                    limit: int | None = None) -> list[Query]:
    """Fine features and perturbed initial poses of the queries of ``split``.

    One entry per query and seed: query ``i``'s perturbation (magnitudes uniform in the
    ranges, random axis and direction) is drawn with the seed ``(seed, i)``, so it does not
    depend on the resolution or on ``limit``.
    """
    frames = load_dataset(data_dir).split(split)[:limit]
    queries = []
    for i, frame in enumerate(frames):
        camera = frame.camera.with_longest_edge(fine_longest_edge)
        image = resize(load_image(frame.image_path).permute(2, 0, 1), camera.width,
                       camera.height)
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            desc = extractor(image[None]).descriptors[0].contiguous()
        ms = (time.perf_counter() - t0) * 1e3
        cpu_ms = (time.process_time() - c0) * 1e3
        for s in seeds:
            rng = np.random.default_rng([s, i])
            cm = rng.uniform(*perturb_cm)
            deg = rng.uniform(*perturb_deg)
            init = perturb_pose(frame.camera.w2c, cm / 100.0, deg, rng)
            name = frame.name if len(seeds) == 1 else f"{frame.name}#{s}"
            queries.append(Query(name, camera, desc, init, ms, cpu_ms))
    return queries


def evaluate(gaussians: Any, queries: list[Query], config: DenseConfig,
             warmup: int = 1) -> dict[str, Any]:
    """Refine every query; per-query rows and the summary."""
    for q in queries[:warmup]:
        refine_dense(gaussians, q.features, q.camera, q.init_w2c, config)
    rows = []
    for q in queries:
        t0, c0 = time.perf_counter(), time.process_time()
        res: DenseResult = refine_dense(gaussians, q.features, q.camera, q.init_w2c, config)
        wall = (time.perf_counter() - t0) * 1e3
        cpu = (time.process_time() - c0) * 1e3
        gt = q.camera.w2c
        rot0, tr0 = pose_errors(q.init_w2c, gt)
        rot1, tr1 = pose_errors(res.w2c, gt)
        tm = res.timing_ms
        ms = {"extract": q.extract_ms, "raster": tm["rasterization"],
              "match": tm["dense_matching"], "pnp": tm["dense_pnp"], "dense": wall}
        ms["total"] = ms["dense"] + ms["extract"]
        ms["total_cpu"] = cpu + q.extract_cpu_ms
        rows.append({
            "name": q.name, "init_cm": 100 * tr0, "init_deg": rot0,
            "cm": 100 * tr1, "deg": rot1, "refined": res.refined, "success": res.success,
            "reason": res.reason,
            "iterations": [
                {"matches": it.num_matches, "inliers": it.num_inliers,
                 **({"cm": 100 * pose_errors(it.w2c, gt)[1], "deg": pose_errors(it.w2c, gt)[0]}
                    if it.w2c is not None else {})}
                for it in res.iterations],
            "ms": ms})
    return {"rows": rows, "summary": summarize(rows)}


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Median errors, recalls and per-stage median milliseconds."""
    def med(key: str) -> float:
        return statistics.median(r[key] for r in rows)

    def recall(cm_key: str, deg_key: str, m: float, deg: float) -> float:
        return sum(r[cm_key] < 100 * m and r[deg_key] < deg for r in rows) / len(rows)

    out: dict[str, Any] = {
        "queries": len(rows), "refined": sum(r["refined"] for r in rows),
        "median_init_cm": med("init_cm"), "median_init_deg": med("init_deg"),
        "median_cm": med("cm"), "median_deg": med("deg"),
        "max_cm": max(r["cm"] for r in rows), "max_deg": max(r["deg"] for r in rows)}
    for m, deg in THRESHOLDS:
        tag = f"{round(100 * m)}cm{round(deg)}deg"
        out[f"init_recall_{tag}"] = recall("init_cm", "init_deg", m, deg)
        out[f"recall_{tag}"] = recall("cm", "deg", m, deg)
    out["median_ms"] = {k: statistics.median(r["ms"][k] for r in rows) for k in STAGES}
    return out


def print_report(result: dict[str, Any], config: DenseConfig) -> None:
    print(f"{'query':<16} {'init cm':>8} {'init deg':>8} {'cm':>7} {'deg':>6} "
          f"{'match':>6} {'inl':>5} " + " ".join(f"{k:>9}" for k in STAGES) + "  note")
    for r in result["rows"]:
        last = r["iterations"][-1] if r["iterations"] else {"matches": 0, "inliers": 0}
        print(f"{r['name']:<16} {r['init_cm']:8.2f} {r['init_deg']:8.2f} {r['cm']:7.2f} "
              f"{r['deg']:6.2f} {last['matches']:6d} {last['inliers']:5d} "
              + " ".join(f"{r['ms'][k]:9.1f}" for k in STAGES) + f"  {r['reason']}")
    s = result["summary"]
    print(f"\nfine {config.fine_longest_edge}, {config.iterations} iteration(s), "
          f"{s['refined']}/{s['queries']} refined")
    print(f"median error: before {s['median_init_cm']:.2f} cm / {s['median_init_deg']:.2f} "
          f"deg, after {s['median_cm']:.2f} cm / {s['median_deg']:.2f} deg "
          f"(max {s['max_cm']:.2f} cm / {s['max_deg']:.2f} deg)")
    for m, deg in THRESHOLDS:
        tag = f"{round(100 * m)}cm{round(deg)}deg"
        print(f"recall {round(100 * m)} cm / {round(deg)} deg: before "
              f"{100 * s[f'init_recall_{tag}']:.0f} %, after {100 * s[f'recall_{tag}']:.0f} %")
    print("median ms: " + ", ".join(f"{k} {v:.1f}" for k, v in s["median_ms"].items()))


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> DenseConfig keyword dict (``ransac.KEY`` nested)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key.startswith("ransac."):
            out.setdefault("ransac", {})[key.split(".", 1)[1]] = value
        else:
            out[key] = value
    return out


def build_config(preset: str, fine_longest_edge: int, iterations: int,
                 overrides: dict[str, Any]) -> DenseConfig:
    base = DENSE_PRESETS[preset].to_dict()
    ransac = {**base.pop("ransac"), **overrides.pop("ransac", {})}
    data = {**base, "fine_longest_edge": fine_longest_edge, "iterations": iterations,
            **overrides, "ransac": ransac}
    return DenseConfig.from_dict(data)


def machine_info() -> dict[str, Any]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"python": sys.version.split()[0], "torch": torch.__version__,
            "platform": platform.platform(), "processor": platform.processor(),
            "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "loadavg": load}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", required=True, help="map directory (gaussians.ply + map.json)")
    p.add_argument("--data", required=True, help="dataset directory (synthetic or COLMAP)")
    p.add_argument("--split", default="test")
    p.add_argument("--fine-longest-edge", type=int, default=160)
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--preset", choices=sorted(DENSE_PRESETS), default="indoor")
    p.add_argument("--perturb-cm", type=float, nargs="+", default=[3.0, 5.0],
                   help="translation perturbation in cm: a value or a range LOW HIGH")
    p.add_argument("--perturb-deg", type=float, nargs="+", default=[1.0, 3.0],
                   help="rotation perturbation in degrees: a value or a range LOW HIGH")
    p.add_argument("--seed", type=int, nargs="+", default=[0],
                   help="perturbation seed(s); several give one row per query and seed")
    p.add_argument("--limit", type=int, default=None, help="first N queries only")
    p.add_argument("--warmup", type=int, default=1, help="untimed warm-up refinements")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="DenseConfig override (repeatable)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    perturb_cm, perturb_deg = _range(args.perturb_cm), _range(args.perturb_deg)

    config = build_config(args.preset, args.fine_longest_edge, args.iterations,
                          parse_overrides(args.overrides))
    loaded = load_map(args.map)
    extractor = create_extractor(loaded.extractor_name)
    queries = prepare_queries(args.data, extractor, args.fine_longest_edge, perturb_cm,
                              perturb_deg, tuple(args.seed), args.split, args.limit)
    result = evaluate(loaded.gaussians, queries, config, args.warmup)
    print_report(result, config)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"args": {k: (str(v) if isinstance(v, Path) else v)
                            for k, v in vars(args).items()},
                   "config": config.to_dict(), "machine": machine_info(), **result}
        args.json.write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
