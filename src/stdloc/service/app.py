"""The localization service: a FastAPI app over maps kept loaded (``stdloc serve``).

Endpoints (JSON; errors are ``{"error": {"code", "message"}}`` with a 4xx for every client
mistake, 503 when the queue is full, 504 on a timeout; a 500 is a bug):

* ``POST /v1/maps/{name}/localize``: multipart form, ``image`` (JPEG/PNG file) and
  ``intrinsics`` (JSON ``{"fx", "fy", "cx", "cy"}`` in pixels of that image) or ``camera``
  (a COLMAP camera line); optional ``prior_w2c`` (tracking mode). 200 with
  :meth:`~stdloc.localize.LocalizationResult.to_dict` plus ``map`` and ``image_size``; a
  localization that fails is a 200 with ``success: false`` and its ``reason``.
* ``GET /v1/maps``: ``{"maps": [{"name", "num_gaussians", "num_landmarks", "feature_dim",
  "extractor", "longest_edge"}]}``.
* ``GET /healthz``: ``{"status": "ok"}``, no key needed.
* ``GET /metrics``: Prometheus text (requests by endpoint and status, latency per stage,
  queue depth), from a registry owned by this app (no global state).

Security: every endpoint but ``/healthz`` needs the API key (``Authorization: Bearer KEY`` or
``X-API-Key: KEY``, compared in constant time) unless the app is built without one. Request
bodies above ``max_body_bytes`` are refused while they stream in (413), images above
``max_pixels`` before they are decoded (413).

Work runs on a thread pool of ``workers`` threads; at most ``max_queue`` localizations are
admitted (running or waiting); the next gets 503 with ``Retry-After``. A request waits at
most ``request_timeout_s`` (504; a localization that has not started is cancelled).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from stdloc.jsonio import jsonable
from stdloc.localize import Localizer
from stdloc.localize.localizer import TIMING_KEYS
from stdloc.service.inputs import InputError, decode_image, parse_camera, parse_prior

__all__ = ["ServiceConfig", "create_app"]

logger = logging.getLogger(__name__)

_FORM_FIELDS = ("image", "intrinsics", "camera", "prior_w2c")
_STAGE_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


@dataclass(frozen=True)
class ServiceConfig:
    """Limits and security of the service.

    Attributes:
        api_key: the key clients must send (None: no authentication; ``stdloc serve`` allows
            that only on a loopback address).
        max_body_bytes: largest request body (413 above).
        max_pixels: largest decoded image, ``width * height`` (413 above; checked from the
            header, before decoding).
        min_image_side: smallest accepted image side (422 below).
        request_timeout_s: longest a request waits for its localization (504 after).
        max_queue: localizations admitted at once, running or waiting (503 beyond).
        workers: localization threads (1 on a 2-core machine: torch already uses both).
    """

    api_key: str | None = None
    max_body_bytes: int = 32 * 1024 * 1024
    max_pixels: int = 40_000_000
    min_image_side: int = 8
    request_timeout_s: float = 60.0
    max_queue: int = 8
    workers: int = 1

    def __post_init__(self) -> None:
        if self.api_key is not None and not self.api_key.strip():
            raise ValueError("ServiceConfig.api_key is empty; give a key or None")
        for name in ("max_body_bytes", "max_pixels", "min_image_side", "max_queue", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"ServiceConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.request_timeout_s > 0:
            raise ValueError(f"ServiceConfig.request_timeout_s must be > 0, got "
                             f"{self.request_timeout_s}")


#: The metrics label of a request whose path matches no route.
UNMATCHED_ROUTE = "<unmatched>"


def _route_template(app: FastAPI, scope: Mapping[str, Any]) -> str:
    """The template of the route ``scope`` matches (``/v1/maps/{name}/localize``), or
    :data:`UNMATCHED_ROUTE`: a bounded set of metric labels."""
    for route in app.router.routes:
        match, _ = route.matches(scope)
        if match == Match.FULL:
            return getattr(route, "path", UNMATCHED_ROUTE)
    return UNMATCHED_ROUTE


def _error(status: int, code: str, message: str,
           headers: Mapping[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status,
                        headers=dict(headers or {}))


class _Metrics:
    """The app's Prometheus metrics, in a registry of its own."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("stdloc_requests", "HTTP requests by endpoint and status",
                                ["endpoint", "status"], registry=self.registry)
        self.latency = Histogram("stdloc_request_seconds", "request latency by endpoint",
                                 ["endpoint"], buckets=_STAGE_BUCKETS, registry=self.registry)
        self.stages = Histogram("stdloc_stage_seconds", "localization time per pipeline stage",
                                ["stage"], buckets=_STAGE_BUCKETS, registry=self.registry)
        self.localizations = Counter("stdloc_localizations", "localizations by map and outcome",
                                     ["map", "success"], registry=self.registry)
        self.queue = Gauge("stdloc_queue_depth", "localizations admitted (running or waiting)",
                           registry=self.registry)


class _WorkQueue:
    """A thread pool with a bounded number of admitted jobs (running + waiting)."""

    def __init__(self, workers: int, max_queue: int, gauge: Gauge) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(workers, "stdloc-localize")
        self._max = max_queue
        self._workers = workers
        self._lock = threading.Lock()
        self._admitted = 0
        self._gauge = gauge
        self._mean_s = 1.0  # running mean of job seconds, for Retry-After

    def retry_after(self) -> int:
        """Seconds a client should wait before retrying (the queue's expected drain time)."""
        return max(1, math.ceil(self._mean_s * self._max / self._workers))

    def submit(self, fn: Any, *args: Any) -> concurrent.futures.Future | None:
        """Start ``fn(*args)`` on the pool, or None if ``max_queue`` jobs are admitted."""
        with self._lock:
            if self._admitted >= self._max:
                return None
            self._admitted += 1
            self._gauge.set(self._admitted)

        def run() -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self._mean_s = 0.8 * self._mean_s + 0.2 * (time.perf_counter() - t0)

        future = self._pool.submit(run)
        future.add_done_callback(self._release)
        return future

    def _release(self, _: concurrent.futures.Future) -> None:
        with self._lock:
            self._admitted -= 1
            self._gauge.set(self._admitted)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _map_info(name: str, loc: Localizer) -> dict[str, Any]:
    return {"name": name, "num_gaussians": len(loc.gaussians),
            "num_landmarks": int(len(loc.landmarks.positions)),
            "feature_dim": int(loc.gaussians.feature_dim),
            "extractor": loc.extractor.name,
            "longest_edge": loc.map_longest_edge}


async def _read_body(request: Request, limit: int) -> bytes:
    """The request body, refused (413) as soon as it exceeds ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise InputError(413, "payload_too_large",
                         f"request body of {declared} bytes exceeds the limit of {limit}")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise InputError(413, "payload_too_large",
                             f"request body exceeds the limit of {limit} bytes")
    return bytes(body)


async def _parse_form(request: Request, limit: int) -> dict[str, Any]:
    """The multipart form's fields (``image`` as bytes, the others as text)."""
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith(("multipart/form-data", "application/x-www-form-urlencoded")):
        raise InputError(415, "unsupported_media_type",
                         f"expected a multipart/form-data body, got content type {ctype!r}")
    body = await _read_body(request, limit)

    async def replay() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, replay).form(max_files=1, max_fields=8)
    except Exception as err:  # starlette raises its own parser errors
        raise InputError(400, "invalid_form", f"the multipart body cannot be parsed ({err})"
                         ) from err
    fields: dict[str, Any] = {}
    for key, value in form.multi_items():
        if key not in _FORM_FIELDS:
            raise InputError(422, "unknown_field", f"unknown form field {key!r}; accepted: "
                             f"{', '.join(_FORM_FIELDS)}")
        if key == "image":
            if not isinstance(value, UploadFile):
                raise InputError(422, "invalid_field", "field 'image' must be a file upload, "
                                 "not a text value")
            fields[key] = await value.read()
        elif isinstance(value, UploadFile):
            raise InputError(422, "invalid_field", f"field {key!r} must be a text value, not "
                             "a file")
        else:
            fields[key] = value
    await form.close()
    if "image" not in fields:
        raise InputError(422, "missing_field", "missing the form field 'image' (a JPEG or "
                         "PNG file)")
    return fields


def create_app(localizers: Mapping[str, Localizer],
               config: ServiceConfig | None = None) -> FastAPI:
    """The service over ``localizers`` (map name -> a loaded :class:`Localizer`)."""
    config = ServiceConfig() if config is None else config
    if not localizers:
        raise ValueError("create_app needs at least one map")
    maps = dict(localizers)
    metrics = _Metrics()
    queue = _WorkQueue(config.workers, config.max_queue, metrics.queue)
    key = None if config.api_key is None else config.api_key.strip().encode()

    app = FastAPI(title="stdloc", description="visual relocalization service",
                  docs_url=None, redoc_url=None)
    app.router.add_event_handler("shutdown", queue.shutdown)
    app.state.maps = maps
    app.state.metrics = metrics

    def authorized(request: Request) -> bool:
        if key is None:
            return True
        given = request.headers.get("x-api-key")
        auth = request.headers.get("authorization", "")
        if given is None and auth[:7].lower() == "bearer ":
            given = auth[7:]
        return given is not None and hmac.compare_digest(given.strip().encode(), key)

    @app.middleware("http")
    async def count_and_authorize(request: Request, call_next: Any) -> Response:
        t0 = time.perf_counter()
        route = request.url.path
        # labelled by route template, never by the raw path: a caller cannot create series
        endpoint = _route_template(app, request.scope)
        if route != "/healthz" and not authorized(request):
            response: Response = _error(401, "unauthorized",
                                        "missing or wrong API key (send 'Authorization: Bearer "
                                        "KEY' or 'X-API-Key: KEY')",
                                        {"WWW-Authenticate": "Bearer"})
        else:
            try:
                response = await call_next(request)
            except Exception:
                metrics.requests.labels(endpoint, "500").inc()
                raise
        metrics.requests.labels(endpoint, str(response.status_code)).inc()
        metrics.latency.labels(endpoint).observe(time.perf_counter() - t0)
        return response

    @app.exception_handler(InputError)
    async def input_error(_: Request, err: InputError) -> JSONResponse:
        return _error(err.status, err.code, err.message)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, err: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(err.status_code, "http_error")
        return _error(err.status_code, code, str(err.detail))

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, err: RequestValidationError) -> JSONResponse:
        return _error(422, "invalid_request", str(err.errors()))

    @app.exception_handler(Exception)
    async def internal_error(_: Request, err: Exception) -> JSONResponse:
        logger.exception("internal error")
        return _error(500, "internal", f"internal error ({type(err).__name__}); this is a bug")

    @app.get("/healthz")
    async def healthz() -> dict[str, Any]:
        return {"status": "ok", "maps": len(maps)}

    @app.get("/v1/maps")
    async def list_maps() -> dict[str, Any]:
        return {"maps": [_map_info(name, loc) for name, loc in maps.items()]}

    @app.get("/metrics")
    async def prometheus() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    def run_localize(name: str, image: Any, camera: Any, prior: Any) -> dict[str, Any]:
        try:
            result = maps[name].localize(image, camera, prior_w2c=prior)
        except ValueError as err:  # Localizer.localize's documented input errors
            raise InputError(422, "invalid_request", str(err)) from err
        for stage in TIMING_KEYS:
            if stage != "total" and result.timing_ms.get(stage, 0.0) > 0:
                metrics.stages.labels(stage).observe(result.timing_ms[stage] / 1e3)
        metrics.stages.labels("total").observe(result.timing_ms["total"] / 1e3)
        metrics.localizations.labels(name, str(result.success).lower()).inc()
        return result.to_dict()

    @app.post("/v1/maps/{name}/localize")
    async def localize(name: str, request: Request) -> Response:
        if name not in maps:
            raise InputError(404, "unknown_map", f"no map named {name!r}; loaded: "
                             f"{', '.join(maps)}")
        fields = await _parse_form(request, config.max_body_bytes)
        image = decode_image(fields["image"], max_pixels=config.max_pixels,
                             min_side=config.min_image_side)
        height, width = image.shape[:2]
        camera = parse_camera(width, height, fields.get("intrinsics"), fields.get("camera"))
        prior = parse_prior(fields["prior_w2c"]) if "prior_w2c" in fields else None
        if prior is not None and maps[name].config.dense is None:
            raise InputError(422, "tracking_unavailable", f"map {name!r} is served without "
                             "the dense stage; tracking mode (prior_w2c) needs it")
        future = queue.submit(run_localize, name, image, camera, prior)
        if future is None:
            return _error(503, "overloaded", f"{config.max_queue} localizations are queued; "
                          "retry later", {"Retry-After": str(queue.retry_after())})
        try:
            out = await asyncio.wait_for(asyncio.wrap_future(future), config.request_timeout_s)
        except asyncio.TimeoutError:
            future.cancel()
            return _error(504, "timeout", f"the localization took longer than "
                          f"{config.request_timeout_s:g} s")
        out.update({"map": name, "image_size": [width, height]})
        return JSONResponse(jsonable(out))

    return app
