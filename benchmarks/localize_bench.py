"""Per-query, per-stage localization latency at longest edge 320 and 640 (CPU; CUDA if present).

The queries of the synthetic demo room are rendered by the room's exact ray caster at each
resolution (intrinsics rescaled), and localized against the demo map (trained at 160 px) with
the sparse stage at the map's training resolution, the dense stage's fine resolution at that
edge (``--fine``: another side; ``--max-fine-factor``: the localizer's cap at a multiple of
the map's resolution, off here) and one dense iteration (the paper's running-time setting).
Medians over the queries (``--repeat`` runs of each) after one warm-up query; the
per-module keys are those of the paper's appendix table. Prints a table, writes JSON::

    python benchmarks/localize_bench.py --map stdloc_demo/map --data stdloc_demo/data \
        --json outputs/localize_bench.json
    # 640x480 queries with the dense stage at 320
    python benchmarks/localize_bench.py --edges 640 --fine 320
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import torch

from stdloc.data.synthetic import SyntheticConfig, SyntheticRoom, load_synthetic
from stdloc.geometry import pose_errors
from stdloc.localize import DENSE_INDOOR, TIMING_KEYS, Localizer, LocalizerConfig

log = logging.getLogger("localize_bench")


def run(map_dir: Path, data_dir: Path, edges: list[int], iterations: int, device: str,
        limit: int | None, max_fine_factor: float | None = None, repeat: int = 1,
        fine: int | None = None) -> list[dict]:
    scene = load_synthetic(data_dir)
    room = SyntheticRoom.from_config(SyntheticConfig.from_dict(scene.info["synthetic"]["config"]))
    queries = scene.split("test")[:limit]
    rows = []
    for edge in edges:
        dense = dataclasses.replace(DENSE_INDOOR, fine_longest_edge=fine or edge,
                                    iterations=iterations)
        # sparse stage at the map's training resolution (a 4x upsampled query does not
        # match a map trained at 160 px), dense stage at ``edge``
        loc = Localizer.from_map(map_dir, LocalizerConfig(dense=dense, upsample_fine=True,
                                                          max_fine_factor=max_fine_factor),
                                 device=device)
        images = []
        for frame in queries:
            cam = frame.camera.with_longest_edge(edge)
            rgb, _ = room.render(cam)
            images.append((rgb, cam, frame.camera.w2c))
        loc.localize(images[0][0], images[0][1])  # warm-up (allocations, kernel load)
        times = {k: [] for k in TIMING_KEYS}
        errors = []
        for rgb, cam, gt in images * repeat:
            if device == "cuda":
                torch.cuda.synchronize()
            r = loc.localize(rgb, cam)
            for k in TIMING_KEYS:
                times[k].append(r.timing_ms[k])
            errors.append(pose_errors(r.w2c, gt) if r.success else (np.inf, np.inf))
        e = np.array(errors)
        fine_cam = loc.dense_camera(images[0][1])
        rows.append({"device": device, "longest_edge": edge, "size": [images[0][1].width,
                                                                      images[0][1].height],
                     "fine_size": [fine_cam.width, fine_cam.height],
                     "dense_iterations": iterations, "num_queries": len(images),
                     "repeat": repeat,
                     "median_ms": {k: float(np.median(v)) for k, v in times.items()},
                     "p90_total_ms": float(np.percentile(times["total"], 90)),
                     "median_translation_error": float(np.median(e[:, 1])),
                     "median_rotation_error_deg": float(np.median(e[:, 0]))})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", type=Path, default=Path("stdloc_demo/map"))
    p.add_argument("--data", type=Path, default=Path("stdloc_demo/data"))
    p.add_argument("--edges", type=int, nargs="+", default=[320, 640])
    p.add_argument("--iterations", type=int, default=1)
    p.add_argument("--limit", type=int, default=None, help="at most this many queries")
    p.add_argument("--fine", type=int, default=None,
                   help="the dense stage's fine side (default: each query edge)")
    p.add_argument("--repeat", type=int, default=1,
                   help="localize every query this many times (medians over all runs; a "
                        "shared machine's timings drift by tens of percent)")
    p.add_argument("--max-fine-factor", type=float, default=None,
                   help="LocalizerConfig.max_fine_factor (default None: the dense stage runs at "
                        "the query's edge even above the map's resolution; the localizer's "
                        "default 1 would cap it at the map's)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows = [r for d in devices
            for r in run(args.map, args.data, args.edges, args.iterations, d, args.limit,
                         args.max_fine_factor, args.repeat, args.fine)]
    keys = TIMING_KEYS
    print(f"{'device':<7}{'size':>9}{'fine':>9}" + "".join(f"{k[:12]:>13}" for k in keys)
          + f"{'med t cm':>10}{'med R deg':>10}")
    for r in rows:
        size = f"{r['size'][0]}x{r['size'][1]}"
        fine = f"{r['fine_size'][0]}x{r['fine_size'][1]}"
        print(f"{r['device']:<7}{size:>9}{fine:>9}"
              + "".join(f"{r['median_ms'][k]:>13.1f}" for k in keys)
              + f"{100 * r['median_translation_error']:>10.2f}"
              + f"{r['median_rotation_error_deg']:>10.3f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"threads": torch.get_num_threads(), "rows": rows},
                                        indent=2))


if __name__ == "__main__":
    main()
