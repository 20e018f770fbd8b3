"""False positives and true positives of the pose verification, per map.

For each ``--case MAP_DIR:DATA_DIR``: ``--num`` seeded images that must fail
(:func:`stdloc.rejection.negative_images`: noise, smooth noise, blank, photos of the other
cases' scenes, mirrored photos of the map's own scene) and the dataset's queries, which
should succeed. Prints a table and writes JSON with every row (verification margin, coverage,
confidence), the material the thresholds of :class:`stdloc.localize.verify.VerifyConfig` are
calibrated on (docs/tuning.md).

    python benchmarks/rejection.py --case stdloc_demo/map:stdloc_demo/data \
        --case maps/temple:../shared/realdata/temple-ring --num 100 --json outputs/rejection.json

``DATA_DIR@K/N`` takes the queries of fold K of N (:func:`stdloc.bench.folds.fold_scene`), for
a map that ``stdloc bench --folds N`` built. Each kind's line gives its median time against
the queries' (a junk image's cost) and how many were stopped at the photos' gate
(``PhotoResult.unseen``: no mapping photo sees them). Run it with ``PYTHONPATH=OTHER/src`` to
measure another tree on the same images.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

from stdloc.bench.folds import load_fold
from stdloc.evaluate import write_json
from stdloc.localize import Localizer
from stdloc.rejection import rejection_report


def _image_dir(data_dir: Path) -> Path:
    return data_dir / "images" if (data_dir / "images").is_dir() else data_dir


def _case(spec: str) -> tuple[Path, Path, str]:
    """``MAP_DIR:DATA_DIR[@K/N]`` -> (map, data directory, ``DATA_DIR[@K/N]``)."""
    map_dir, data = spec.split(":", 1)
    return Path(map_dir), Path(data.partition("@")[0]), data


def _cost(rows: list[dict]) -> dict[str, dict]:
    """Per kind (the queries, then each negative kind): count, accepted, stopped at the
    photos' gate, median ms, and that median over the queries'."""
    kinds = ["query"] + sorted({r["kind"] for r in rows if r["role"] == "negative"})
    base = float(np.median([r["ms"] for r in rows if r["role"] == "positive"]))
    out = {}
    for kind in kinds:
        mine = [r for r in rows if r["kind"] == kind]
        ms = float(np.median([r["ms"] for r in mine]))
        out[kind] = {"num": len(mine), "accepted": sum(r["success"] for r in mine),
                     "unseen": sum(bool(r.get("unseen")) for r in mine), "median_ms": ms,
                     "ratio": ms / base}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--case", action="append", required=True, help="MAP_DIR:DATA_DIR[@K/N]")
    p.add_argument("--foreign", action="append", type=Path, default=[],
                   help="more folders of photos of other scenes (negatives for every map)")
    p.add_argument("--num", type=int, default=100, help="negatives per map")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-verify", action="store_true",
                   help="accept every PnP pose (the paper's rule), for comparison")
    p.add_argument("--query-turns", type=int, nargs="*", default=None, metavar="K",
                   help="LocalizerConfig.query_turns (quarter turns; none given: no turns; "
                        "default: the config's default)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    from stdloc.rejection import negative_images

    cases = [_case(c) for c in args.case]
    results = {}
    for i, (map_dir, data_dir, data) in enumerate(cases):
        queries = load_fold(data).split("test")
        others = sorted({_image_dir(d) for _, d, _ in cases if d != data_dir})
        others += [d for d in args.foreign if d.resolve() != _image_dir(data_dir).resolve()]
        negs = negative_images(queries[0].camera, args.num, seed=args.seed + i,
                               foreign=others, own=[_image_dir(data_dir)])
        from stdloc.localize import LocalizerConfig
        from stdloc.localize.verify import VerifyConfig

        config = LocalizerConfig(verify=VerifyConfig(enabled=not args.no_verify))
        if args.no_verify:  # still compute the statistics, accept everything
            config = LocalizerConfig(verify=VerifyConfig(min_margin=-2.0, min_coverage=0.0))
        if args.query_turns is not None:
            config = dataclasses.replace(config, query_turns=tuple(args.query_turns))
        loc = Localizer.from_map(map_dir, config)
        rep = rejection_report(loc, negs, queries[0].camera, queries, progress=True)
        results[str(map_dir)] = rep
        n, q = rep["negatives"], rep["positives"]
        print(f"{map_dir}: negatives accepted {n['accepted']}/{n['num']} "
              f"(max margin {n['max_margin']}), by kind {n['by_kind']}; "
              f"queries accepted {q['accepted']}/{q['num']} (min margin {q['min_margin']})")
        print("  accepted negatives:", n["accepted_labels"][:10])
        rep["cost"] = _cost(rep["rows"])
        print("  | kind | n | accepted | stopped at the photos' gate | median ms | x queries |")
        print("  |---|---|---|---|---|---|")
        for kind, c in rep["cost"].items():
            print(f"  | {kind} | {c['num']} | {c['accepted']} | {c['unseen']} | "
                  f"{c['median_ms']:.0f} | {c['ratio']:.2f} |")
    if args.json is not None:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
