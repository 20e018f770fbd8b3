"""Arguments and helpers several ``stdloc`` commands share (device, dataset, localizer, Ray)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["add_dataset_args", "add_device_arg", "add_localizer_args", "add_ray_args",
           "add_synthetic_args", "device_from_args", "key_value", "localizer_config",
           "parse_floats", "photo_options", "ray_options", "scene_from_args",
           "synthetic_config", "toml_value"]

#: The :class:`~stdloc.data.synthetic.SyntheticConfig` fields :func:`add_synthetic_args` sets.
SYNTHETIC_FIELDS = ("width", "height", "num_train", "num_test", "num_points", "seed")

log = logging.getLogger("stdloc")


def add_device_arg(p: argparse.ArgumentParser) -> None:
    """``--device`` (auto, cpu, cuda, cuda:N)."""
    from stdloc.device import DEVICE_HELP

    p.add_argument("--device", default="auto", help=DEVICE_HELP)


def device_from_args(args: argparse.Namespace):
    """The torch device ``--device`` names (logged)."""
    from stdloc.device import resolve_device

    device = resolve_device(args.device)
    log.info("device: %s", device)
    return device


def add_dataset_args(p: argparse.ArgumentParser) -> None:
    """How a dataset folder is read: ``--format``, masks, CLAHE, undistortion."""
    p.add_argument("--format", default="auto",
                   choices=["auto", "colmap", "7scenes", "cambridge", "blender", "synthetic"],
                   help="dataset format (default: detected)")
    p.add_argument("--masks-dir", type=Path, default=None,
                   help="validity masks (white = use the pixel), named like the images")
    p.add_argument("--clahe", action="store_true", help="CLAHE-equalise every image")
    p.add_argument("--undistort-dir", type=Path, default=None,
                   help="undistort distorted cameras into this folder (else: an error)")


def scene_from_args(args: argparse.Namespace):
    """The :class:`~stdloc.data.frames.Scene` of ``args.data_dir``, read as the dataset
    arguments say."""
    from stdloc.data import load_dataset

    return load_dataset(args.data_dir, args.format, masks_dir=args.masks_dir, clahe=args.clahe,
                      undistort_dir=args.undistort_dir)


def parse_floats(text: str, n: int, what: str) -> tuple[float, ...]:
    """``n`` comma-separated numbers; a ValueError naming ``what`` otherwise."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n:
        raise ValueError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    return values


def toml_value(text: str) -> Any:
    """A ``KEY=VALUE`` flag's value as TOML (numbers, booleans, strings, arrays, inline
    tables); a bare word that is no TOML value is the string itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def key_value(item: str, flag: str, example: str) -> tuple[str, str | None, Any]:
    """A ``KEY=VALUE`` or ``TABLE.KEY=VALUE`` flag as ``(KEY or TABLE, KEY or None, value)``,
    the value read by :func:`toml_value`.

    Raises:
        ValueError: no ``=`` or no key, naming ``flag`` and an ``example``.
    """
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"{flag} {item!r}: expected KEY=VALUE (e.g. {example})")
    head, dot, field = key.partition(".")
    return head, (field if dot else None), toml_value(text.strip())


def add_localizer_args(p: argparse.ArgumentParser) -> None:
    """The localizer settings a command line may change (dense stage, photo refinement,
    resolutions)."""
    p.add_argument("--no-dense", action="store_true",
                   help="no dense stage (it runs where the photo refinement fails or its pose "
                        "is rejected, and in the paper's pipeline)")
    p.add_argument("--no-photos", action="store_true",
                   help="no photo refinement: the paper's sparse-to-dense pipeline alone")
    p.add_argument("--photo-set", action="append", default=[], metavar="KEY=VALUE",
                   help="one photo-refinement setting (a PhotoConfig field), repeatable: "
                        "num_photos=8, max_keypoints=4096, ransac.max_reproj_error=2.0; "
                        "values are TOML")
    p.add_argument("--iterations", type=int, default=None,
                   help="dense iterations, where the dense stage runs (default 4, the indoor "
                        "preset; 1 in tracking mode). With the photo refinement on, the dense "
                        "stage runs only for queries whose refinement fails or is rejected")
    p.add_argument("--fine-longest-edge", type=int, default=None,
                   help="dense fine resolution (default 640, capped at the image size)")
    p.add_argument("--sparse-longest-edge", type=int, default=None,
                   help="sparse query resolution (default: the map's training resolution)")
    p.add_argument("--keypoints", choices=["auto", "scene", "extractor"], default=None,
                   help="sparse keypoints: the scene-specific detector (scene), the "
                        "extractor's own (extractor), or auto (default: the detector when "
                        "the map has one)")
    p.add_argument("--query-turns", type=int, nargs="*", default=None, metavar="K",
                   choices=(1, 2, 3),
                   help="quarter turns at which a query that the upright features do not "
                        "localize is described too, for queries rolled against the map "
                        "(default: 2, upside down; '1 2 3' for any roll; none given: off)")


def photo_options(items: list[str], enabled: bool = True) -> bool | dict[str, Any]:
    """The ``photos`` localizer option of ``--photo-set`` flags: ``enabled`` without any, else
    a table of :class:`~stdloc.localize.photos.PhotoConfig` fields (``ransac.X`` nested).

    Raises:
        ValueError: a flag without ``=``, or flags together with ``--no-photos``.
    """
    if not items:
        return enabled
    if not enabled:
        raise ValueError("--photo-set configures the photo refinement, which --no-photos "
                         "turns off; give one or the other")
    table: dict[str, Any] = {}
    for item in items:
        key, field, value = key_value(item, "--photo-set", "num_photos=8")
        if field is None:
            table[key] = value
        else:
            table.setdefault(key, {})[field] = value
    return table


def localizer_config(args: argparse.Namespace):
    """The :class:`~stdloc.localize.LocalizerConfig` of the localizer arguments."""
    from stdloc.localize import LocalizerConfig

    return LocalizerConfig.from_options({
        "dense": not args.no_dense,
        "photos": photo_options(args.photo_set, not args.no_photos),
        "iterations": args.iterations,
        "fine_longest_edge": args.fine_longest_edge,
        "sparse_longest_edge": args.sparse_longest_edge, "keypoints": args.keypoints,
        "query_turns": None if args.query_turns is None else tuple(args.query_turns)})


def add_ray_args(p: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]``, ``--ray-cpus``, ``--ray-batch``."""
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run on Ray (needs stdloc[ray]): a local instance, or the cluster at "
                        "ADDRESS (auto, ray://host:10001)")
    p.add_argument("--ray-cpus", type=int, default=None,
                   help="CPUs of a local Ray instance (default: all)")
    p.add_argument("--ray-batch", type=int, default=4, help="queries per actor call")


def ray_options(args: argparse.Namespace, threads: int | None = None):
    """The :class:`~stdloc.ray_engine.RayOptions` of the Ray arguments (None without ``--ray``)."""
    from stdloc.ray_engine import RayOptions
    from stdloc.threads import default_threads

    if args.ray is None:
        return None
    return RayOptions(address=None if args.ray == "local" else args.ray,
                      num_cpus=args.ray_cpus, threads=threads or default_threads(),
                      batch_size=args.ray_batch)


def add_synthetic_args(p: argparse.ArgumentParser) -> None:
    """The synthetic room's size and seed (``--width``, ``--height``, ``--num-train``,
    ``--num-test``, ``--num-points``, ``--seed``), defaults from ``SyntheticConfig``."""
    from stdloc.data.synthetic import SyntheticConfig

    d = SyntheticConfig()
    for name in SYNTHETIC_FIELDS:
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(d, name))


def synthetic_config(args: argparse.Namespace, **fields):
    """The ``SyntheticConfig`` of the :func:`add_synthetic_args` arguments (and ``fields``)."""
    from stdloc.data.synthetic import SyntheticConfig

    return SyntheticConfig(**{name: getattr(args, name) for name in SYNTHETIC_FIELDS}, **fields)
