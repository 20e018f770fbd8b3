"""Running the service: map loading, the API key rule, uvicorn (``stdloc serve``)."""

from __future__ import annotations

import ipaddress
import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from stdloc.localize import Localizer, LocalizerConfig, open_localizer

__all__ = ["API_KEY_ENV", "free_loopback_port", "is_loopback", "launch_local", "load_maps",
           "map_folders", "read_api_key", "serve", "stop"]

logger = logging.getLogger(__name__)

#: Environment variable holding the API key when no ``--api-key-file`` is given.
API_KEY_ENV = "STDLOC_API_KEY"


def parse_map_spec(spec: str) -> tuple[str, Path]:
    """``NAME=PATH`` or ``PATH`` (named after the folder) -> ``(name, path)``."""
    name, sep, path = spec.partition("=")
    if not sep:
        path = spec
        name = Path(spec.rstrip("/\\")).name
    if not name or not path:
        raise ValueError(f"map {spec!r}: expected NAME=PATH or PATH")
    return name, Path(path)


def map_folders(specs: Sequence[str]) -> dict[str, Path]:
    """Map name -> folder of each ``NAME=PATH`` or ``PATH``; duplicate names and missing
    folders are errors."""
    folders: dict[str, Path] = {}
    for spec in specs:
        name, path = parse_map_spec(spec)
        if name in folders:
            raise ValueError(f"two maps are named {name!r}; name them with NAME=PATH")
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: map folder not found (for map {name!r})")
        folders[name] = path
    return folders


def load_maps(specs: Sequence[str], config: LocalizerConfig | None = None,
              device: torch.device | str = "cpu") -> dict[str, Localizer]:
    """Load every map once (``NAME=PATH`` or ``PATH``, :func:`map_folders`) onto
    ``device``."""
    config = LocalizerConfig() if config is None else config
    maps: dict[str, Localizer] = {}
    for name, path in map_folders(specs).items():
        maps[name] = open_localizer(path, config, device=device)
        logger.info("map %r loaded from %s (%d Gaussians)", name, path,
                    maps[name].num_gaussians)
    return maps


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or a name) binds to the loopback interface only."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def read_api_key(path: Path | None, no_auth: bool, host: str,
                 environ: Mapping[str, str] = os.environ) -> str | None:
    """The API key from ``path`` or ``$STDLOC_API_KEY``; None only with ``no_auth`` on a
    loopback ``host``.

    Raises:
        ValueError: no key and authentication not disabled, ``no_auth`` on a non-loopback
            address, or an empty key file.
        FileNotFoundError: ``path`` does not exist.
    """
    if no_auth:
        if not is_loopback(host):
            raise ValueError(f"--no-auth is allowed only on a loopback address, not {host!r}; "
                             "give --api-key-file or set $" + API_KEY_ENV)
        return None
    if path is not None:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: API key file not found")
        key = path.read_text(encoding="utf-8").strip()
        if not key:
            raise ValueError(f"{path}: the API key file is empty")
        return key
    key = environ.get(API_KEY_ENV, "").strip()
    if not key:
        raise ValueError(f"no API key: give --api-key-file PATH or set ${API_KEY_ENV} "
                         "(or --no-auth on a loopback address)")
    return key


#: Connections uvicorn accepts beyond the admitted and waiting requests (probes, metrics,
#: requests refused on their headers) before it answers 503 itself.
EXTRA_CONNECTIONS = 32


def serve(maps: Mapping[str, object], *, host: str = "127.0.0.1", port: int = 8000,
          api_key: str | None = None, warm_up: bool = True, **limits: object) -> None:
    """Run the service with uvicorn until interrupted (``maps``: name -> a loaded
    :class:`Localizer` or a :class:`~stdloc.service.engines.MapEngine`; ``limits``:
    :class:`ServiceConfig` fields). With ``warm_up``, ``/readyz`` answers 503 until each map
    has run one localization (the first builds the native kernels)."""
    import uvicorn

    from stdloc.service.app import ServiceConfig, create_app

    config = ServiceConfig(api_key=api_key, **limits)  # type: ignore[arg-type]
    app = create_app(maps, config, warm_up=warm_up)  # type: ignore[arg-type]
    logger.info("serving %d map(s) on http://%s:%d (%s)", len(maps), host, port,
                "API key required" if api_key else "no authentication")
    uvicorn.run(app, host=host, port=port, log_level="warning",
                limit_concurrency=config.max_queue + config.max_waiting + EXTRA_CONNECTIONS)


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def launch_local(maps: Sequence[str], args: Sequence[str] = (), *, log: Path,
                 env: Mapping[str, str] | None = None, timeout_s: float = 300.0,
                 probe: str = "/readyz") -> tuple[subprocess.Popen, str]:
    """Start ``stdloc serve MAPS --host 127.0.0.1`` on a free port in a subprocess (for tests
    and benchmarks); return it and its URL once ``probe`` answers 200 (``/readyz``: warmed
    up; ``/healthz``: listening).

    Raises:
        RuntimeError: the server exited or did not answer within ``timeout_s`` (the log's
            content is in the message).
    """
    import httpx

    port = free_loopback_port()
    cmd = [sys.executable, "-m", "stdloc.cli", "serve", *maps, "--host", "127.0.0.1",
           "--port", str(port), *args]
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                env=dict(os.environ if env is None else env))
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"stdloc serve exited with {proc.returncode}:\n{log.read_text()}")
        try:
            if httpx.get(url + probe, timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    stop(proc)
    raise RuntimeError(f"stdloc serve did not answer in {timeout_s:g} s:\n{log.read_text()}")


def stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """Terminate a server process, killing it if it does not exit in ``timeout_s``."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
