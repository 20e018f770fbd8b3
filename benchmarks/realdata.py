"""stdloc and the SIFT + PnP baseline side by side on real and object-centric scenes.

For each scene: ``stdloc map`` (timed; reused when the map directory is complete), the
dataset's queries localized by stdloc (sparse and dense) and by
:mod:`stdloc.baselines.sift_pnp` built on the same mapping images, in the same run. Prints a
table (medians, recalls at (5 cm, 5 deg), (2 cm, 2 deg) and at 2 % of the scene radius /
2 deg, success rate, ms per query, mapping seconds) with the ratios stdloc / baseline, and
writes every summary as JSON.

Scenes (``--scenes``, default all that are present):

* ``temple-ring``, ``herz-jesus-p25``: ``../shared/realdata`` (``$STDLOC_REALDATA_DIR``);
  posed photos without points, so the map triangulates its initial points.
* ``object``: the synthetic object on white (:mod:`stdloc.data.synthetic_object`), written
  under ``--work``; Blender layout, white background.

    python benchmarks/realdata.py --work outputs/realdata --json outputs/realdata.json
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

from stdloc.baselines import SiftPnPLocalizer, evaluate_sift_pnp
from stdloc.data.formats import load_dataset
from stdloc.evaluate import evaluate_queries, write_evaluation, write_json
from stdloc.localize import Localizer
from stdloc.mapping.pipeline import build_map, get_map_preset
from stdloc.paths import realdata_dir

SCENES = {
    # name: (dataset folder relative to the realdata root or None, map longest edge)
    "temple-ring": ("temple-ring", 320),
    "herz-jesus-p25": ("herz-jesus-p25", 320),
    "object": (None, 160),
}


def _dataset(name: str, work: Path) -> Path | None:
    sub, _ = SCENES[name]
    if sub is None:
        from stdloc.data.synthetic_object import generate_object_scene

        return generate_object_scene(work / "object_data", progress=False)
    path = realdata_dir() / sub
    if not path.is_dir():
        return None
    return path


def _row(method: str, summary: dict[str, Any], stage: str) -> dict[str, Any]:
    s = summary[stage]
    rel = s.get("recall_relative", {})
    return {"method": method, "median_t": s["median_translation_error"],
            "median_r": s["median_rotation_error_deg"], "success": s["success_rate"],
            "r5cm": s["recall"]["5cm_5deg"], "r2cm": s["recall"]["2cm_2deg"],
            "r2pct": rel.get("2pct_2deg"), "ms": summary["timing_ms"]["total"]}


def run_scene(name: str, data: Path, work: Path, longest_edge: int,
              preset: str = "cpu-quick") -> dict[str, Any]:
    """Map, evaluate stdloc and the baseline on one scene; returns the JSON record."""
    scene = load_dataset(data)
    queries = scene.split("test")
    map_dir = work / "maps" / name
    t0 = time.perf_counter()
    build_map(scene, map_dir, get_map_preset(preset, longest_edge=longest_edge),
              progress=False)
    mapping_s = time.perf_counter() - t0
    loc = Localizer.from_map(map_dir)
    rows, summary = evaluate_queries(loc, queries, progress=False)
    write_evaluation(work / "eval" / name / "stdloc", rows, summary)
    t0 = time.perf_counter()
    baseline = SiftPnPLocalizer.build(scene.split("train"), work / "sift_pnp" / name,
                                      progress=False)
    base_build_s = time.perf_counter() - t0
    b_rows, b_summary = evaluate_sift_pnp(baseline, queries, progress=False)
    write_evaluation(work / "eval" / name / "sift-pnp", b_rows, b_summary)
    meta = json.loads((map_dir / "map.json").read_text())
    return {"scene": name, "preset": preset, "longest_edge": longest_edge,
            "num_queries": len(queries), "scene_radius": summary["scene_radius"],
            "stdloc": summary, "sift_pnp": b_summary, "mapping_s": mapping_s,
            "sift_pnp_build_s": base_build_s,
            "map_metrics": meta["stages"]["gaussians"]["metrics"],
            "rows": [_row("stdloc-sparse", summary, "sparse"),
                     _row("stdloc-dense", summary, "dense"),
                     _row("sift-pnp", b_summary, "sparse")]}


def _fmt(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v * scale:.{digits}f}"


def print_table(records: list[dict[str, Any]]) -> None:
    print("| scene (preset) | method | median t (mm) | median R (deg) | success | 5cm/5deg | "
          "2cm/2deg | 2%/2deg | ms/query | map s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for rec in records:
        for r in rec["rows"]:
            build = rec["sift_pnp_build_s"] if r["method"] == "sift-pnp" else rec["mapping_s"]
            scene = f"{rec['scene']} ({rec.get('preset', 'cpu-quick')})"
            print(f"| {scene} | {r['method']} | {_fmt(r['median_t'], 1e3)} | "
                  f"{_fmt(r['median_r'], 1, 3)} | {_fmt(r['success'], 100, 0)} % | "
                  f"{_fmt(r['r5cm'], 100, 0)} % | {_fmt(r['r2cm'], 100, 0)} % | "
                  f"{_fmt(r['r2pct'], 100, 0)} % | {_fmt(r['ms'], 1, 0)} | {build:.0f} |")
        dense, base = rec["rows"][1], rec["rows"][2]
        ratio = [(dense[k] / base[k]) if base[k] else math.nan for k in ("median_t", "median_r")]
        print(f"| {rec['scene']} | ratio dense/sift-pnp | {_fmt(ratio[0])}x | "
              f"{_fmt(ratio[1])}x | | | | | {_fmt(dense['ms'] / base['ms'])}x | |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=Path("outputs/realdata"))
    p.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--preset", action="append", default=[], metavar="SCENE=PRESET",
                   help="mapping preset of a scene (default cpu-quick for every scene), e.g. "
                        "temple-ring=cpu-real")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    presets = dict(item.split("=", 1) for item in args.preset)
    unknown = sorted(set(presets) - set(SCENES))
    if unknown:
        p.error(f"--preset: unknown scenes {unknown}")
    records = []
    for name in args.scenes:
        data = _dataset(name, args.work)
        if data is None:
            print(f"{name}: not found under {realdata_dir()}; skipped", file=sys.stderr)
            continue
        records.append(run_scene(name, data, args.work, SCENES[name][1],
                                 presets.get(name, "cpu-quick")))
    print_table(records)
    if args.json is not None:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
