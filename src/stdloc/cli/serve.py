"""The ``stdloc serve``, ``stdloc view`` and ``stdloc kernels`` commands: the HTTP service, the
3D viewer, and building the native kernels ahead of serving."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from stdloc.cli.common import (
    add_device_arg,
    add_localizer_args,
    device_from_args,
    localizer_config,
)

__all__ = ["register"]

log = logging.getLogger("stdloc")


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve maps over HTTP (FastAPI; needs stdloc[serve])")
    p.add_argument("maps", nargs="+",
                   help="map folders, each NAME=PATH or PATH (named after the folder)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-key-file", type=Path, default=None,
                   help="file holding the API key (else $STDLOC_API_KEY)")
    p.add_argument("--no-auth", action="store_true",
                   help="no API key (allowed only on a loopback address)")
    p.add_argument("--workers", type=int, default=1, help="localization threads (default 1)")
    p.add_argument("--max-queue", type=int, default=8,
                   help="localizations admitted at once, bodies read (default 8)")
    p.add_argument("--max-waiting", type=int, default=32,
                   help="requests waiting for admission, first come first served, bodies "
                        "unread; more get 503 (default 32)")
    p.add_argument("--timeout", type=float, default=60.0,
                   help="seconds per request, admission wait included (default 60); "
                        "clients may ask for less with X-Request-Timeout")
    p.add_argument("--no-warm-up", action="store_true",
                   help="skip the startup localization per map (/readyz is 200 at once)")
    p.add_argument("--max-body-mb", type=float, default=32.0)
    p.add_argument("--max-megapixels", type=float, default=40.0)
    ray = p.add_argument_group("scale-out on Ray Serve (needs stdloc[ray-serve])")
    ray.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                     help="serve through Ray Serve: a local Ray instance, or the cluster at "
                          "ADDRESS ('auto': the one this machine belongs to)")
    ray.add_argument("--replicas", type=int, default=1,
                     help="replicas per map (default 1)")
    ray.add_argument("--max-replicas", type=int, default=None,
                     help="autoscale each map between --min-replicas and this")
    ray.add_argument("--min-replicas", type=int, default=1)
    ray.add_argument("--cpus-per-replica", type=float, default=1.0)
    ray.add_argument("--gpus-per-replica", type=float, default=0.0,
                     help="GPUs per replica (replicas with a GPU localize on CUDA)")
    add_localizer_args(p)
    add_device_arg(p)
    p.set_defaults(func=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    from stdloc.service.app import ServiceConfig
    from stdloc.service.serve import load_maps, map_folders, read_api_key, serve

    # the key first: a bad key or key file fails in a second, not after the maps load
    key = read_api_key(args.api_key_file, args.no_auth, args.host)
    limits = {"workers": args.workers, "max_queue": args.max_queue,
              "max_waiting": args.max_waiting, "request_timeout_s": args.timeout,
              "max_body_bytes": int(args.max_body_mb * 2**20),
              "max_pixels": int(args.max_megapixels * 1e6)}
    if args.ray is not None:
        from stdloc.service.ray_serve import ReplicaOptions, run

        replicas = ReplicaOptions(args.replicas, args.min_replicas, args.max_replicas,
                                  args.cpus_per_replica, args.gpus_per_replica)
        run(map_folders(args.maps), ServiceConfig(api_key=key, **limits),
            localizer_config(args), replicas, address=args.ray or None, host=args.host,
            port=args.port, warm_up=not args.no_warm_up)
        return 0
    maps = load_maps(args.maps, localizer_config(args), device=device_from_args(args))
    serve(maps, host=args.host, port=args.port, api_key=key, warm_up=not args.no_warm_up,
          **limits)
    return 0


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="a 3D web viewer of a map and its evaluation (viser; "
                                    "needs stdloc[viewer])")
    p.add_argument("map_dir", type=Path)
    p.add_argument("--eval", type=Path, default=None, dest="eval_dir",
                   help="an output folder of `stdloc evaluate`: its queries at GT and "
                        "estimated poses, coloured by error")
    p.add_argument("--data", type=Path, default=None,
                   help="the map's dataset (default: the one recorded in map.json)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-splats", type=int, default=200_000,
                   help="show at most this many Gaussians, the most opaque (default 200k)")
    p.set_defaults(func=_run_view)


def _run_view(args: argparse.Namespace) -> int:
    from stdloc.viewer import serve

    serve(args.map_dir, args.data, args.eval_dir, host=args.host, port=args.port,
          max_splats=args.max_splats)
    return 0


def _add_kernels(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("kernels", help="build (or load) the native CPU kernels now and say "
                                       "which rasterizer this machine uses (deployments "
                                       "run it at build time)")
    p.add_argument("--require", action="store_true",
                   help="exit 1 when the native kernel cannot be built (a container build "
                        "should fail rather than ship the slow fallback)")
    p.set_defaults(func=_run_kernels)


def _run_kernels(args: argparse.Namespace) -> int:
    import json
    import os
    import time

    import torch

    from stdloc.render import resolve_backend
    from stdloc.render.cpu_backend import _cpu_flags, native_available

    t0 = time.perf_counter()
    native = native_available()
    report = {"native_cpu_kernel": native, "simd_flags": _cpu_flags(),
              "cpu_backend": resolve_backend("auto", torch.device("cpu")),
              "cuda": torch.cuda.is_available(),
              "torch_extensions_dir": os.environ.get("TORCH_EXTENSIONS_DIR"),
              "seconds": round(time.perf_counter() - t0, 2)}
    print(json.dumps(report))
    if args.require and not native:
        log.error("the native CPU kernel could not be built (see the warning above)")
        return 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``stdloc`` parser."""
    _add_serve(sub)
    _add_view(sub)
    _add_kernels(sub)
