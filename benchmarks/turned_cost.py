"""The turned retry's cost as the photos grow (``LocalizerConfig.query_turns``).

A query the upright path cannot localize is described turned (one more ALIKE pass at the
photos' resolution, :func:`stdloc.features.keypoints.describe_turned`) and refined from the
photos its turned descriptors retrieve (:func:`stdloc.localize.photos.refine_with_photos`
without a pose: the retrieval index's shortlist, ranked by mutual matches, then one
refinement). This times both, and the process's peak RSS, on photo databases of random
photos (2,048 keypoints of 64-D each, as alike-t's photos) with a retrieval index, each size
in a fresh child process:

    python benchmarks/turned_cost.py --photos 200 2000 --json outputs/turned_cost.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _child(num_photos: int, repeats: int, keypoints: int = 2048) -> dict:
    """One size: build the database, then time the turned pass ``repeats`` times."""
    import torch

    from stdloc.cameras import Camera
    from stdloc.features import create_extractor
    from stdloc.features.keypoints import describe_turned, detect_and_describe
    from stdloc.geometry import look_at
    from stdloc.localize.photos import PhotoConfig, refine_with_photos
    from stdloc.photodb import PhotoDatabase

    width, height, per_photo, dim = 640, 480, keypoints, 64
    cams = []
    for i in range(num_photos):
        a = 2 * np.pi * i / num_photos
        cams.append(Camera.from_params(500, 500, width / 2, height / 2, width, height,
                                       look_at(np.array([4 * np.cos(a), 4 * np.sin(a), 0.0]),
                                               np.zeros(3))))
    db = PhotoDatabase.random(cams, per_photo, dim).with_index(64)
    before = _peak_rss_mb()
    ext = create_extractor("alike-t")
    image = torch.rand(height, width, 3, generator=torch.Generator().manual_seed(1))
    query = detect_and_describe(ext, image, keypoints)
    describe_ms, refine_ms = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        turned = describe_turned(ext, image, query.xy, (2,))[2]
        t1 = time.perf_counter()
        refine_with_photos(db, type(query)(query.xy, turned, query.scores), cams[0],
                           None, PhotoConfig(), 4.0)
        t2 = time.perf_counter()
        describe_ms.append(1e3 * (t1 - t0))
        refine_ms.append(1e3 * (t2 - t1))
    return {"photos": num_photos, "describe_turned_ms": float(np.median(describe_ms)),
            "turned_refinement_ms": float(np.median(refine_ms)),
            "peak_rss_mb_before": before, "peak_rss_mb_after": _peak_rss_mb()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--photos", type=int, nargs="+", default=[200, 2000])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--keypoints", type=int, default=2048,
                   help="keypoints per photo and per query (e.g. 4096: what photos.strong_score "
                        "gives a façade)")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child is not None:
        print(json.dumps(_child(args.child, args.repeats, args.keypoints)))
        return 0
    rows = []
    for n in args.photos:
        out = subprocess.run([sys.executable, __file__, "--child", str(n), "--repeats",
                              str(args.repeats), "--keypoints", str(args.keypoints)],
                             check=True, capture_output=True, text=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("| photos | describe turned, ms | turned refinement, ms | peak RSS before / after the "
          "turned passes, MB |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['photos']:,} | {r['describe_turned_ms']:.0f} | "
              f"{r['turned_refinement_ms']:.0f} | {r['peak_rss_mb_before']:.0f} / "
              f"{r['peak_rss_mb_after']:.0f} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
