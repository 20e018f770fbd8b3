"""The ``stdloc serve`` and ``stdloc view`` commands: the HTTP service and the 3D viewer."""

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
                   help="localizations admitted at once; more get 503 (default 8)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per request")
    p.add_argument("--max-body-mb", type=float, default=32.0)
    p.add_argument("--max-megapixels", type=float, default=40.0)
    add_localizer_args(p)
    add_device_arg(p)
    p.set_defaults(func=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    from stdloc.service.serve import load_maps, read_api_key, serve

    maps = load_maps(args.maps, localizer_config(args), device=device_from_args(args))
    key = read_api_key(args.api_key_file, args.no_auth, args.host)
    serve(maps, host=args.host, port=args.port, api_key=key, workers=args.workers,
          max_queue=args.max_queue, request_timeout_s=args.timeout,
          max_body_bytes=int(args.max_body_mb * 2**20),
          max_pixels=int(args.max_megapixels * 1e6))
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


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``stdloc`` parser."""
    _add_serve(sub)
    _add_view(sub)
