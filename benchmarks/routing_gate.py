"""How many mutual matches real queries and junk keep with a map's photos: the routing gate's
calibration (``RoutingConfig.min_match_ratio``).

For each ``MAP=DATA`` pair (a map with photos and its dataset; ``--fold K/N``: the queries
of fold K of N, :func:`stdloc.bench.folds.fold_scene`, for a map built by ``stdloc bench
--folds``), every query's best mutual-match count over its 20 photos from the map's
retrieval index (ranked as the photo refinement and the routing rank them) is divided by
the map's typical count (the median over 64 photos of a photo's best count with its other
photos, as ``routing.npz`` stores it). The same is done for uniform noise (three seeds) and
for three photos of every other dataset given, resized to the query camera. Prints, per
map, the typical count, the lowest real share and the highest noise and other-scene shares.

    python benchmarks/routing_gate.py ROOM_MAP=ROOM_DATA TEMPLE_MAP=TEMPLE_DATA \\
        HERZ_FOLD0_MAP=HERZ_DATA@0/5 --json gate.json
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch

from stdloc.bench.folds import load_fold
from stdloc.features import create_extractor
from stdloc.features.keypoints import detect_and_describe
from stdloc.localize.photos import PhotoConfig, match_counts, match_scale, photo_camera
from stdloc.localize.query import as_image
from stdloc.mapdir import read_map_json
from stdloc.photodb import PHOTOS_NPZ, load_photos
from stdloc.tensor_ops import resize_image


def _queries(spec: str):
    """``DATA`` or ``DATA@K/N`` -> (dataset root, its queries)."""
    return Path(spec.partition("@")[0]), load_fold(spec).split("test")


def _best(db, extractor, image: torch.Tensor, camera, config: PhotoConfig) -> int:
    """A query's best mutual-match count over its 20 retrieved photos."""
    cam = photo_camera(camera, db)
    query = detect_and_describe(extractor, resize_image(image, cam.width, cam.height),
                                config.max_keypoints, config.nms_radius)
    candidates, _ = db.index.search(query.descriptors.numpy(), 20)
    if len(candidates) == 0:
        return 0
    return int(match_counts(db, query.descriptors, candidates, config.min_similarity).max())


def measure(pairs: list[tuple[Path, str]]) -> dict[str, dict]:
    config = PhotoConfig()
    scenes = {spec: _queries(spec) for _, spec in pairs}
    out = {}
    for map_dir, spec in pairs:
        db = load_photos(map_dir / PHOTOS_NPZ)
        extractor = create_extractor(read_map_json(map_dir)["feature_extractor"]["name"])
        scale = match_scale(db, min_similarity=config.min_similarity)
        root, queries = scenes[spec]
        real = [_best(db, extractor, as_image(f.image_path), f.camera, config) for f in queries]
        cam = queries[0].camera
        rng = np.random.default_rng(0)
        noise = [_best(db, extractor, torch.from_numpy(
            rng.integers(0, 256, (cam.height, cam.width, 3)).astype(np.float32) / 255.0),
            cam, config) for _ in range(3)]
        others = []
        for other_root, other in {r: q for r, q in scenes.values()}.items():
            if other_root == root:
                continue
            for f in other[:3]:
                image = resize_image(as_image(f.image_path), cam.width, cam.height)
                others.append(_best(db, extractor, image, cam, config))
        out[f"{map_dir}"] = {"scale": scale, "real": real, "noise": noise, "others": others}
        share = {k: np.asarray(v, float) / max(scale, 1.0) for k, v in out[f"{map_dir}"].items()
                 if k != "scale"}
        print(f"{map_dir} | {len(real)} | {scale:.0f} | {share['real'].min():.2f} | "
              f"{share['noise'].max():.2f} | "
              f"{share['others'].max() if len(others) else float('nan'):.2f}", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("pairs", nargs="+", metavar="MAP=DATA[@K/N]")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    pairs = [(Path(s.split("=", 1)[0]), s.split("=", 1)[1]) for s in args.pairs]
    print("map | queries | typical matches | real, lowest share | noise, highest | "
          "other scenes, highest")
    result = measure(pairs)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
