"""Accuracy in each room of a building: a chunked map against one-room maps and SIFT + PnP.

The synthetic building (``stdloc synth --rooms RxC``) is mapped three ways, each with the same
mapping settings (default: the ``cpu-quick`` preset at the views' resolution):

* **chunked**: ``stdloc map --chunks N`` (default one chunk per room) of every mapping view
  (``--chunk-depth-ratio R`` / ``--chunk-far-stride K``: its chunks' points capped at R
  times each view's median depth with every K-th point beyond kept,
  ``ChunkConfig.max_depth_ratio`` / ``far_point_stride``; ``inf`` turns the cap off);
* **one room**: for every room, a map of the mapping views standing in it (and the points
  they see, as a chunk gets);
* **sift-pnp**: the SIFT + PnP baseline on every mapping view.

Every query is localized by all three (the one-room map of the room it stands in). Per room:
the queries, each method's median translation / rotation error and (2 cm, 2 deg) recall,
and the paired comparison of the chunked map against the one-room map and against SIFT
(per-query wins / losses, bootstrap 95 % interval of the ratio of medians,
:func:`stdloc.bench.stats.paired_comparison`). Queries standing in a doorway belong to the
room their centre is in.

    python benchmarks/building_rooms.py --rooms 2 2 --work outputs/building \
        --json outputs/building.json

Prints the table and writes the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.baselines import SiftPnPLocalizer, evaluate_sift_pnp
from stdloc.bench.rows import stage_errors
from stdloc.bench.stats import paired_comparison
from stdloc.cli.common import photo_options
from stdloc.data import load_dataset
from stdloc.data.synthetic import SyntheticConfig, generate
from stdloc.data.synthetic.building import room_of
from stdloc.evaluate import evaluate_queries
from stdloc.localize import LocalizerConfig, open_localizer
from stdloc.mapping.chunks import build_from_settings, camera_centres, views_scene


def _rooms_of(config: SyntheticConfig, frames) -> np.ndarray:
    return room_of(config, camera_centres(list(frames))[:, :2])


def _summary(err: dict[str, list[float]]) -> dict[str, float]:
    t, r = np.asarray(err["translation"]), np.asarray(err["rotation_deg"])
    return {"median_t": float(np.median(t)), "median_r": float(np.median(r)),
            "recall_2cm_2deg": float(np.mean((t < 0.02) & (r < 2.0)))}


def _subset(err: dict[str, list[float]], keep: np.ndarray) -> dict[str, list[float]]:
    return {k: [v for v, m in zip(vals, keep, strict=True) if m] for k, vals in err.items()}


def run(args: argparse.Namespace) -> dict[str, Any]:
    config = SyntheticConfig(seed=args.seed, width=args.width, height=args.height,
                             num_train=args.views, num_test=args.queries,
                             rooms=tuple(args.rooms))
    work = args.work
    data = generate(work / "data", config)
    scene = load_dataset(data)
    settings: dict[str, Any] = {"preset": args.preset, "gaussians": dict(args.gaussians)}
    times: dict[str, float] = {}
    num_rooms = config.num_rooms

    t0 = time.perf_counter()
    chunked_dir = work / "chunked"
    chunks = {"num_chunks": args.chunks or num_rooms, "max_depth_ratio": args.chunk_depth_ratio,
              "far_point_stride": args.chunk_far_stride}
    build_from_settings(scene, chunked_dir, {**settings, "chunks": {
        k: v for k, v in chunks.items() if v is not None}}, progress=False)
    times["chunked_map_s"] = time.perf_counter() - t0

    train, queries = scene.split("train"), scene.split("test")
    train_room, query_room = _rooms_of(config, train), _rooms_of(config, queries)
    room_dirs = []
    t0 = time.perf_counter()
    for room in range(num_rooms):
        frames = [f for f, r in zip(train, train_room, strict=True) if r == room]
        room_dirs.append(build_from_settings(views_scene(scene, frames), work / f"room_{room}",
                                             settings, progress=False))
    times["room_maps_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    sift = SiftPnPLocalizer.open(train, work / "sift", progress=False)
    times["sift_map_s"] = time.perf_counter() - t0

    loc_config = LocalizerConfig.from_options({"photos": photo_options(args.photo_set)})
    chunked = open_localizer(chunked_dir, loc_config)
    radius = chunked.scene_radius
    c_rows, _ = evaluate_queries(chunked, queries, progress=False, radius=radius)
    s_rows, _ = evaluate_sift_pnp(sift, queries, progress=False)
    by_name = {}
    for room in range(num_rooms):
        todo = [q for q, r in zip(queries, query_room, strict=True) if r == room]
        rows, _ = evaluate_queries(open_localizer(room_dirs[room], loc_config), todo,
                                   progress=False, radius=radius)
        by_name.update({r["name"]: r for r in rows})
    r_rows = [by_name[q.name] for q in queries]

    errors = {"chunked": stage_errors(c_rows, "dense"), "one-room": stage_errors(r_rows, "dense"),
              "sift-pnp": stage_errors(s_rows, "sparse")}
    chunk_of = [r.get("chunk") for r in c_rows]
    rooms = []
    for room in list(range(num_rooms)) + [None]:
        keep = (query_room == room) if room is not None else np.ones(len(queries), bool)
        sub = {m: _subset(e, keep) for m, e in errors.items()}
        rooms.append({
            "room": "all" if room is None else room, "num_queries": int(keep.sum()),
            **{m: _summary(e) for m, e in sub.items()},
            "chunked_vs_room": paired_comparison(sub["chunked"], sub["one-room"]),
            "chunked_vs_sift": paired_comparison(sub["chunked"], sub["sift-pnp"]),
            "chunks": sorted({c for c, k in zip(chunk_of, keep, strict=True) if k and c})})
    ms = {m: float(np.median([r["ms_total"] for r in rows]))
          for m, rows in (("chunked", c_rows), ("one-room", r_rows), ("sift-pnp", s_rows))}
    return {"config": config.to_dict(), "settings": settings, "photo_set": args.photo_set,
            "times": times,
            "ms_per_query": ms, "rooms": rooms}


def _fmt(s: dict[str, float]) -> str:
    return (f"{1e3 * s['median_t']:.2f} mm / {s['median_r']:.3f} deg, "
            f"{100 * s['recall_2cm_2deg']:.0f} %")


def _ci(c: dict[str, Any]) -> str:
    t = c["translation"]
    lo, hi = t["ratio_ci95"] if t["ratio_ci95"] else (math.nan, math.nan)
    return f"{t['wins']}/{t['losses']}, [{lo:.2f}, {hi:.2f}]"


def print_table(result: dict[str, Any]) -> None:
    print("room | n | chunked | one-room map | sift-pnp | chunked vs room (t wins/losses, "
          "ratio CI) | chunked vs sift | chunks")
    for r in result["rooms"]:
        print(f"{r['room']} | {r['num_queries']} | {_fmt(r['chunked'])} | {_fmt(r['one-room'])} | "
              f"{_fmt(r['sift-pnp'])} | {_ci(r['chunked_vs_room'])} | "
              f"{_ci(r['chunked_vs_sift'])} | {', '.join(r['chunks'])}")
    print("mapping s:", {k: round(v) for k, v in result["times"].items()},
          "ms per query:", {k: round(v) for k, v in result["ms_per_query"].items()})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rooms", type=int, nargs=2, default=(2, 2), metavar=("ROWS", "COLS"))
    p.add_argument("--views", type=int, default=440, help="mapping views of the building")
    p.add_argument("--queries", type=int, default=40, help="queries of the building")
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="cpu-quick")
    p.add_argument("--set", dest="gaussians", action="append", default=[], metavar="KEY=VALUE",
                   type=lambda s: (s.split("=")[0], json.loads(s.split("=")[1])),
                   help="a Gaussian-stage field for every map (steps=500)")
    p.add_argument("--chunks", type=int, default=None, help="chunks (default: one per room)")
    p.add_argument("--chunk-depth-ratio", type=float, default=None, metavar="R",
                   help="the chunked map's ChunkConfig.max_depth_ratio (default: ChunkConfig's; "
                        "inf: no cap)")
    p.add_argument("--chunk-far-stride", type=int, default=None, metavar="K",
                   help="the chunked map's ChunkConfig.far_point_stride (default: ChunkConfig's)")
    p.add_argument("--photo-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a PhotoConfig field for every localizer (distance_scale=extent); "
                        "rerun with the same --work to localize the maps already built again")
    p.add_argument("--work", type=Path, default=Path("outputs/building"))
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s",
                        datefmt="%H:%M:%S")
    result = run(args)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, allow_nan=True))
    print_table(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
