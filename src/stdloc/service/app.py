"""The localization service: a FastAPI app over maps kept loaded (``stdloc serve``).

Endpoints (JSON; errors are ``{"error": {"code", "message"}}`` with a 4xx for every client
mistake, 503 when overloaded, 504 on a timeout; a 500 is a bug):

* ``POST /v1/maps/{name}/localize``: multipart form, ``image`` (JPEG/PNG file) and
  ``intrinsics`` (JSON ``{"fx", "fy", "cx", "cy"}`` in pixels of that image) or ``camera``
  (a COLMAP camera line); optional ``prior_w2c`` (tracking mode); optional header
  ``X-Request-Timeout: SECONDS`` (a deadline shorter than the server's). 200 with
  :meth:`~stdloc.localize.LocalizationResult.to_dict` plus ``map`` and ``image_size``; a
  localization that fails is a 200 with ``success: false`` and its ``reason``.
* ``GET /v1/maps``: ``{"maps": [{"name", "num_gaussians", "num_landmarks", "feature_dim",
  "extractor", "longest_edge", "tracking"}]}``.
* ``GET /healthz``: liveness, ``{"status": "ok"}``, no key needed.
* ``GET /readyz``: readiness, no key needed: 503 ``{"status": "warming", "maps": {...}}``
  until every map has run its warm-up localization (``create_app(..., warm_up=True)``),
  then 200 ``{"status": "ready"}``; ``"failed"`` names a map whose warm-up raised.
* ``GET /metrics``: Prometheus text (requests by route template and status, latency per
  stage, admitted and waiting requests, refusals, timeouts and the stages their
  cancellations stopped at), from a registry owned by this app (no global state).

Security: every endpoint but the probes needs the API key (``Authorization: Bearer KEY`` or
``X-API-Key: KEY``, compared in constant time) unless the app is built without one.

Admission comes before work. A localize request is checked on its headers (map name, content
type, declared length, timeout header), then admitted first come, first served: at most
``max_queue`` requests hold a slot (their bodies read and decoded, on worker threads, their
localization running or waiting for one of ``workers`` threads) and at most ``max_waiting``
more wait for a slot with their bodies unread. Beyond that, or when no slot frees before the
request's deadline, the answer is 503 with ``Retry-After`` and nothing of the body was read.
Bodies above ``max_body_bytes`` are refused while they stream in (413), images above
``max_pixels`` before they are decoded (413).

A request that reaches its deadline gets 504, and its localization is cancelled: one not yet
started never starts, a running one stops at its next stage boundary
(:mod:`stdloc.localize.cancel`), and only then is its slot handed on.
"""

from __future__ import annotations

import asyncio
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
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from stdloc.jsonio import jsonable
from stdloc.localize import (
    ChunkedLocalizer,
    LocalizationCancelledError,
    LocalizationInputError,
    Localizer,
)
from stdloc.localize.localizer import TIMING_KEYS
from stdloc.service.admission import Admission, OverloadedError, Workers, discard_outcome
from stdloc.service.engines import LocalEngine, MapEngine
from stdloc.service.forms import check_headers, parse_form, request_timeout
from stdloc.service.inputs import InputError, decode_image, parse_camera, parse_prior
from stdloc.service.metrics import ServiceMetrics

__all__ = ["ServiceConfig", "create_app"]

logger = logging.getLogger(__name__)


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
        max_queue: localizations admitted at once (bodies read; running or waiting for a
            worker).
        max_waiting: requests that may wait for admission beyond those, first come first
            served, bodies unread (503 with ``Retry-After`` beyond, or when the wait
            outlasts the request's timeout).
        workers: localization threads (1 on a 2-core machine: torch already uses both).
    """

    api_key: str | None = None
    max_body_bytes: int = 32 * 1024 * 1024
    max_pixels: int = 40_000_000
    min_image_side: int = 8
    request_timeout_s: float = 60.0
    max_queue: int = 8
    max_waiting: int = 32
    workers: int = 1

    def __post_init__(self) -> None:
        if self.api_key is not None and not self.api_key.strip():
            raise ValueError("ServiceConfig.api_key is empty; give a key or None")
        for name in ("max_body_bytes", "max_pixels", "min_image_side", "max_queue", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"ServiceConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_waiting < 0:
            raise ValueError(f"ServiceConfig.max_waiting must be >= 0, got {self.max_waiting}")
        if not self.request_timeout_s > 0:
            raise ValueError(f"ServiceConfig.request_timeout_s must be > 0, got "
                             f"{self.request_timeout_s}")


#: Routes that answer without the API key (probes).
_OPEN_ROUTES = ("/healthz", "/readyz")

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


def _engines(localizers: Mapping[str, Localizer | ChunkedLocalizer | MapEngine]
             ) -> dict[str, MapEngine]:
    return {name: LocalEngine(m) if isinstance(m, Localizer | ChunkedLocalizer) else m
            for name, m in localizers.items()}


class _Service:
    """The state behind one app: its maps, limits, metrics, admission and workers."""

    def __init__(self, localizers: Mapping[str, Localizer | MapEngine], config: ServiceConfig,
                 warm_up: bool) -> None:
        self.config = config
        self.engines = _engines(localizers)
        self.infos = {name: engine.info() for name, engine in self.engines.items()}
        self.metrics = ServiceMetrics()
        self.admission = Admission(config.max_queue, config.max_waiting, self.metrics)
        self.workers = Workers(config.workers)
        self.readiness = {name: "warming" if warm_up else "ready" for name in self.engines}
        self._key = None if config.api_key is None else config.api_key.strip().encode()

    def authorized(self, request: Request) -> bool:
        if self._key is None:
            return True
        given = request.headers.get("x-api-key")
        auth = request.headers.get("authorization", "")
        if given is None and auth[:7].lower() == "bearer ":
            given = auth[7:]
        return given is not None and hmac.compare_digest(given.strip().encode(), self._key)

    def retry_after(self) -> str:
        """Seconds until the admitted and waiting jobs should have drained."""
        queued = self.admission.admitted + self.admission.waiting + 1
        return str(max(1, math.ceil(self.workers.mean_s * queued / self.workers.workers)))

    def start_warm_up(self) -> None:
        """One warm-up job per map on the worker threads; each marks its map ready."""
        for name, engine in self.engines.items():
            def job(name: str = name, engine: MapEngine = engine) -> None:
                try:
                    seconds = engine.warm_up()
                except Exception:
                    logger.exception("warm-up of map %r failed", name)
                    self.readiness[name] = "failed"
                    return
                self.readiness[name] = "ready"
                self.metrics.warm_up.labels(name).set(seconds)
                logger.info("map %r warmed up in %.1f s", name, seconds)
            self.workers.submit(job)

    def run_localize(self, name: str, image: Any, camera: Any, prior: Any,
                     cancel: threading.Event) -> dict[str, Any]:
        """One localization on a worker thread, its stages timed into the metrics. The
        localizer's input errors are the client's (422); anything else is a bug (500)."""
        try:
            out = self.engines[name].localize(image, camera, prior, cancel.is_set)
        except LocalizationInputError as err:
            raise InputError(422, "invalid_request", str(err)) from err
        except LocalizationCancelledError as err:
            self.metrics.cancelled.labels(err.stage).inc()
            raise
        timing = out["timing_ms"]
        for stage in TIMING_KEYS:
            if stage != "total" and timing.get(stage, 0.0) > 0:
                self.metrics.stages.labels(stage).observe(timing[stage] / 1e3)
        self.metrics.stages.labels("total").observe(timing["total"] / 1e3)
        self.metrics.localizations.labels(name, str(out["success"]).lower()).inc()
        return out

    def overloaded(self, message: str) -> JSONResponse:
        self.metrics.refused.inc()
        return _error(503, "overloaded", message, {"Retry-After": self.retry_after()})

    async def admitted_localize(self, name: str, request: Request, timeout: float,
                                deadline: float) -> tuple[dict[str, Any], int, int] | Response:
        """Read, decode and localize a request that holds an admission slot; the slot is
        released when its job ends (a timed-out job at its next stage boundary)."""
        config = self.config
        submitted = False
        try:
            fields = await parse_form(request, config.max_body_bytes)
            image = await asyncio.to_thread(decode_image, fields["image"],
                                            max_pixels=config.max_pixels,
                                            min_side=config.min_image_side)
            height, width = image.shape[:2]
            camera = parse_camera(width, height, fields.get("intrinsics"), fields.get("camera"))
            prior = parse_prior(fields["prior_w2c"]) if "prior_w2c" in fields else None
            if prior is not None and not self.infos[name]["tracking"]:
                raise InputError(422, "tracking_unavailable", f"map {name!r} is served "
                                 "without the dense stage and without photos; tracking mode "
                                 "(prior_w2c) needs one of them")
            cancel = threading.Event()
            job = self.workers.submit(self.run_localize, name, image, camera, prior, cancel)
            job.add_done_callback(lambda _: self.admission.release_threadsafe())
            submitted = True
            pending = asyncio.wrap_future(job)
            try:
                done, _ = await asyncio.wait({pending},
                                             timeout=max(0.0, deadline - time.monotonic()))
            except asyncio.CancelledError:  # the client went away
                cancel.set()
                job.cancel()
                raise
            if not done:
                cancel.set()  # a running job stops at its next stage boundary
                job.cancel()  # a waiting one never starts
                pending.add_done_callback(discard_outcome)
                self.metrics.timeouts.inc()
                return _error(504, "timeout", f"the request did not finish within {timeout:g} "
                              "s; its localization was cancelled")
            out = pending.result()
        finally:
            if not submitted:
                self.admission.release()
        return out, width, height

    async def localize(self, name: str, request: Request) -> Response:
        """``POST /v1/maps/{name}/localize``: headers checked, admission, then the job."""
        config = self.config
        timeout = request_timeout(request, config.request_timeout_s)
        deadline = time.monotonic() + timeout
        if name not in self.engines:
            raise InputError(404, "unknown_map", f"no map named {name!r}; loaded: "
                             f"{', '.join(self.engines)}")
        check_headers(request, config.max_body_bytes)
        try:  # admission before any byte of the body is read
            if not await self.admission.acquire(deadline - time.monotonic()):
                return self.overloaded(f"no localization slot became free within {timeout:g} "
                                       "s; retry later")
        except OverloadedError:
            return self.overloaded(f"{config.max_queue} localizations are admitted and "
                                   f"{config.max_waiting} wait; retry later")
        answer = await self.admitted_localize(name, request, timeout, deadline)
        if isinstance(answer, Response):
            return answer
        out, width, height = answer
        out.update({"map": name, "image_size": [width, height]})
        return JSONResponse(jsonable(out))


def _add_error_handlers(app: FastAPI) -> None:
    """The error table: every error as ``{"error": {"code", "message"}}``."""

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


def _add_middleware(app: FastAPI, svc: _Service) -> None:
    """Authentication (all but the probes) and the request metrics."""

    @app.middleware("http")
    async def count_and_authorize(request: Request, call_next: Any) -> Response:
        t0 = time.perf_counter()
        # labelled by route template, never by the raw path: a caller cannot create series
        endpoint = _route_template(app, request.scope)
        if request.url.path not in _OPEN_ROUTES and not svc.authorized(request):
            response: Response = _error(401, "unauthorized",
                                        "missing or wrong API key (send 'Authorization: Bearer "
                                        "KEY' or 'X-API-Key: KEY')",
                                        {"WWW-Authenticate": "Bearer"})
        else:
            try:
                response = await call_next(request)
            except Exception:
                svc.metrics.requests.labels(endpoint, "500").inc()
                raise
        svc.metrics.requests.labels(endpoint, str(response.status_code)).inc()
        svc.metrics.latency.labels(endpoint).observe(time.perf_counter() - t0)
        return response


def _add_routes(app: FastAPI, svc: _Service) -> None:
    """The probes, the map list, the metrics and the localize route."""

    @app.get("/healthz")
    async def healthz() -> dict[str, Any]:
        return {"status": "ok", "maps": len(svc.engines)}

    @app.get("/readyz")
    async def readyz() -> Response:
        states = svc.readiness.values()
        ready = all(state == "ready" for state in states)
        status = "ready" if ready else ("failed" if "failed" in states else "warming")
        return JSONResponse({"status": status, "maps": dict(svc.readiness)},
                            status_code=200 if ready else 503,
                            headers=None if ready else {"Retry-After": svc.retry_after()})

    @app.get("/v1/maps")
    async def list_maps() -> dict[str, Any]:
        return {"maps": [{"name": name, **info} for name, info in svc.infos.items()]}

    @app.get("/metrics")
    async def prometheus() -> Response:
        return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.post("/v1/maps/{name}/localize")
    async def localize(name: str, request: Request) -> Response:
        return await svc.localize(name, request)


def create_app(localizers: Mapping[str, Localizer | MapEngine],
               config: ServiceConfig | None = None, *, warm_up: bool = False) -> FastAPI:
    """The service over ``localizers`` (map name -> a loaded :class:`Localizer`, or any
    :class:`~stdloc.service.engines.MapEngine`).

    Args:
        warm_up: at startup, run one localization per map on the worker threads (kernels
            built, caches filled) before ``/readyz`` answers 200; without it the app is
            ready at once.
    """
    if not localizers:
        raise ValueError("create_app needs at least one map")
    svc = _Service(localizers, ServiceConfig() if config is None else config, warm_up)
    app = FastAPI(title="stdloc", description="visual relocalization service",
                  docs_url=None, redoc_url=None)
    if warm_up:
        app.router.add_event_handler("startup", svc.start_warm_up)
    app.router.add_event_handler("shutdown", svc.workers.shutdown)
    app.state.maps = svc.engines
    app.state.metrics = svc.metrics
    app.state.readiness = svc.readiness
    _add_middleware(app, svc)
    _add_error_handlers(app)
    _add_routes(app, svc)
    return app
