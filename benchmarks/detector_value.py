"""What the scene-specific detector buys, and how long it needs to train (issue 24, item 4).

For each ``--scene MAP_DIR:DATA_DIR`` this localizes the dataset's queries:

* with the map's own detector (the paper's setting);
* with the extractor's own keypoints instead (``SparseConfig.keypoints = "extractor"``),
  the "generic detector", which needs no detector training at all;
* with the detector retrained for each of ``--steps``, in a copy of the map where only the
  detector stage is rebuilt.

It reports the sparse stage and the full pipeline: median errors, recall at (2 % of the scene
radius, 2 deg) and (5 cm, 5 deg), and the detector's training seconds.

    python benchmarks/detector_value.py --scene stdloc_demo/map:stdloc_demo/data \\
        --steps 100 250 --json outputs/detector_value.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from stdloc.data import load_dataset
from stdloc.evaluate import evaluate_queries, write_json
from stdloc.localize import Localizer, LocalizerConfig
from stdloc.localize.sparse import SparseConfig
from stdloc.mapdir import load_map
from stdloc.mapping.pipeline import build_map, map_config_from_table


def _figures(summary: dict[str, Any], stage: str) -> dict[str, Any]:
    s = summary[stage]
    return {"median_cm": 100 * s["median_translation_error"],
            "median_deg": s["median_rotation_error_deg"],
            "recall_2pct_2deg": s["recall_relative"]["2pct_2deg"],
            "recall_5cm_5deg": s["recall"]["5cm_5deg"]}


def _evaluate(map_dir: Path, frames: list, config: LocalizerConfig) -> dict[str, Any]:
    localizer = Localizer.from_map(map_dir, config)
    _, summary = evaluate_queries(localizer, frames, progress=False)
    return {"sparse": _figures(summary, "sparse"), "full": _figures(summary, "dense")}


def _retrained(map_dir: Path, data: Path, steps: int, work: Path) -> tuple[Path, float]:
    """A copy of ``map_dir`` whose detector is retrained for ``steps``; its train seconds."""
    out = work / f"detector_{steps}"
    shutil.copytree(map_dir, out)
    meta = load_map(out, load_gaussians=False).meta
    recorded = meta.get("build", {}).get("settings") or {}
    table = {**recorded, "detector": {**recorded.get("detector", {}), "steps": steps}}
    (out / meta["stages"]["detector"]["file"]).unlink()
    map_json = out / "map.json"
    record = json.loads(map_json.read_text())
    del record["stages"]["detector"]
    map_json.write_text(json.dumps(record))
    build_map(load_dataset(data), out, map_config_from_table(table), stages=("detector",),
              progress=False)
    seconds = load_map(out, load_gaussians=False).stage("detector")["metrics"]["train_seconds"]
    return out, float(seconds)


def run_scene(map_dir: Path, data: Path, steps: list[int], work: Path) -> list[dict[str, Any]]:
    frames = load_dataset(data).split("test")
    own = load_map(map_dir, load_gaussians=False).stage("detector")
    base = LocalizerConfig()
    extractor = dataclasses.replace(base, sparse=SparseConfig(keypoints="extractor"))
    rows = [{"variant": f"scene detector, {own['config']['steps']} steps (map's own)",
             "train_seconds": own["metrics"]["train_seconds"],
             **_evaluate(map_dir, frames, base)},
            {"variant": "extractor keypoints (no detector)", "train_seconds": 0.0,
             **_evaluate(map_dir, frames, extractor)}]
    for n in steps:
        retrained, seconds = _retrained(map_dir, data, n, work)
        rows.append({"variant": f"scene detector, {n} steps", "train_seconds": seconds,
                     **_evaluate(retrained, frames, base)})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", action="append", required=True, metavar="MAP_DIR:DATA_DIR")
    p.add_argument("--steps", type=int, nargs="*", default=[100, 250])
    p.add_argument("--json", type=Path, default=Path("outputs/detector_value.json"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    record: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="stdloc-detector-value-") as tmp:
        for spec in args.scene:
            map_dir, _, data = spec.partition(":")
            rows = run_scene(Path(map_dir), Path(data), args.steps, Path(tmp) / Path(map_dir).name)
            record[map_dir] = rows
            for r in rows:
                s, f = r["sparse"], r["full"]
                print(f"{map_dir}: {r['variant']:<40} train {r['train_seconds']:6.1f} s | "
                      f"sparse {s['median_cm']:.2f} cm / {s['median_deg']:.3f} deg, "
                      f"(2%, 2deg) {100 * s['recall_2pct_2deg']:.0f} % | full "
                      f"{f['median_cm']:.2f} cm / {f['median_deg']:.3f} deg, (2%, 2deg) "
                      f"{100 * f['recall_2pct_2deg']:.0f} %, (5cm, 5deg) "
                      f"{100 * f['recall_5cm_5deg']:.0f} %", flush=True)
    write_json(args.json, record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
