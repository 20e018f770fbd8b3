"""Scale-out on Ray Serve: ``stdloc serve --ray [ADDRESS]`` (needs the ``stdloc[ray-serve]``
extra).

One Ray Serve application, ``stdloc``:

* a :class:`MapReplica` deployment per map (``map-NAME``): each replica loads its map once,
  warms up, and localizes one query at a time; ``num_replicas`` (or autoscaling bounds) and
  the GPUs and CPUs per replica come from the command line;
* one ingress replica that runs the very FastAPI app of :func:`stdloc.service.app.create_app`
  over :class:`RayEngine` engines, so authentication, the limits, admission, the error table
  and the metrics are the same code as in a single process. Its ``workers`` (the localizations
  it has in flight) default to the total number of map replicas.

A timed-out request cancels its Ray Serve call; the replica's localization then stops at its
next stage boundary (:mod:`stdloc.localize.cancel`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.cameras import Camera
from stdloc.localize import LocalizationInputError, LocalizerConfig
from stdloc.localize.cancel import LocalizationCancelledError, StopCheck
from stdloc.service.app import ServiceConfig, create_app

__all__ = ["APP_NAME", "RayEngine", "ReplicaOptions", "build_application", "run"]

logger = logging.getLogger(__name__)

#: The Ray Serve application's name.
APP_NAME = "stdloc"
#: How often a waiting call checks its request's cancel flag (seconds).
_POLL_S = 0.05


@dataclass(frozen=True)
class ReplicaOptions:
    """How each map's deployment scales.

    Attributes:
        num_replicas: fixed replica count (ignored with ``max_replicas``).
        min_replicas, max_replicas: autoscaling bounds (``max_replicas`` None: fixed).
        num_cpus: CPUs reserved per replica.
        num_gpus: GPUs per replica (a replica with GPUs localizes on ``cuda``).
    """

    num_replicas: int = 1
    min_replicas: int = 1
    max_replicas: int | None = None
    num_cpus: float = 1.0
    num_gpus: float = 0.0

    def __post_init__(self) -> None:
        if self.num_replicas < 1 or self.min_replicas < 0:
            raise ValueError(f"replica counts must be positive, got {self}")
        if self.max_replicas is not None and self.max_replicas < max(1, self.min_replicas):
            raise ValueError(f"max_replicas {self.max_replicas} is below min_replicas "
                             f"{self.min_replicas}")
        if self.num_cpus < 0 or self.num_gpus < 0:
            raise ValueError(f"num_cpus and num_gpus must be >= 0, got {self}")

    @property
    def most_replicas(self) -> int:
        return self.num_replicas if self.max_replicas is None else self.max_replicas

    def deployment_options(self) -> dict[str, Any]:
        """Keyword arguments of ``Deployment.options``."""
        options: dict[str, Any] = {
            "ray_actor_options": {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus},
            # one localization at a time per replica, one more queued: the router spreads
            # the rest over the other replicas
            "max_ongoing_requests": 2,
        }
        if self.max_replicas is None:
            options["num_replicas"] = self.num_replicas
        else:
            options["autoscaling_config"] = {"min_replicas": self.min_replicas,
                                             "max_replicas": self.max_replicas,
                                             "target_ongoing_requests": 1}
        return options


class MapReplica:
    """A Ray Serve replica holding one map (wrapped by :func:`build_application`)."""

    def __init__(self, map_dir: str, config: LocalizerConfig, warm_up: bool,
                 threads: int) -> None:
        import torch

        from stdloc.localize import open_localizer

        torch.set_num_threads(threads)  # the replica's CPUs, not the machine's
        device = "cuda" if torch.cuda.is_available() else "cpu"
        self._localizer = open_localizer(Path(map_dir), config, device=device)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, "stdloc-replica")
        #: the seconds the replica's warm-up took (0: not warmed up)
        self.warm_up_s = self._localizer.warm_up() if warm_up else 0.0

    def warm_up_seconds(self) -> float:
        """How long this replica's warm-up took (it ran in the constructor, before Serve
        routes a request to the replica)."""
        return self.warm_up_s

    def info(self) -> dict[str, Any]:
        from stdloc.service.engines import localizer_info

        return localizer_info(self._localizer)

    async def localize(self, image: np.ndarray, camera: Camera,
                       prior_w2c: np.ndarray | None) -> dict[str, Any]:
        """The localization's ``to_dict()``; a cancelled call stops at a stage boundary."""
        stop = threading.Event()

        def run() -> dict[str, Any]:
            return self._localizer.localize(image, camera, prior_w2c=prior_w2c,
                                            should_stop=stop.is_set).to_dict()

        try:
            return await asyncio.wrap_future(self._pool.submit(run))
        except asyncio.CancelledError:
            stop.set()
            raise


class RayEngine:
    """A :class:`~stdloc.service.engines.MapEngine` over a map's Ray Serve deployment."""

    def __init__(self, handle: Any, info: Mapping[str, Any]) -> None:
        self._handle = handle
        self._info = dict(info)

    def info(self) -> dict[str, Any]:
        return dict(self._info)

    def localize(self, image: np.ndarray, camera: Camera, prior_w2c: np.ndarray | None,
                 should_stop: StopCheck) -> dict[str, Any]:
        from ray.exceptions import RayTaskError

        response = self._handle.localize.remote(image, camera, prior_w2c)
        while True:
            try:
                return response.result(timeout_s=_POLL_S)
            except TimeoutError:
                if should_stop():
                    response.cancel()
                    raise LocalizationCancelledError("the replica's next stage") from None
            except RayTaskError as err:  # the replica's input errors keep their type
                cause = getattr(err, "cause", None)
                if isinstance(cause, LocalizationInputError):
                    raise LocalizationInputError(str(cause)) from None
                raise

    def warm_up(self) -> float:
        """The seconds a replica's warm-up took: each replica warms up in its constructor,
        so this waits until one is up and asks it."""
        return float(self._handle.warm_up_seconds.remote().result())


def _ingress_class() -> type:
    from ray import serve

    @serve.ingress()
    class Ingress:
        """The FastAPI app of :func:`create_app` over the maps' deployments."""

        async def __init__(self, config: ServiceConfig, **handles: Any) -> None:
            self._engines = {name: RayEngine(handle, await handle.info.remote())
                             for name, handle in handles.items()}
            self._config = config

        def __serve_build_asgi_app__(self) -> Any:
            # /readyz answers 200 once a replica of every map reports its warm-up
            return create_app(self._engines, self._config, warm_up=True)

    return Ingress


def build_application(maps: Mapping[str, Path], config: ServiceConfig,
                      localizer: LocalizerConfig | None = None,
                      replicas: ReplicaOptions = ReplicaOptions(), *,
                      warm_up: bool = True) -> Any:
    """The Ray Serve application serving ``maps`` (name -> map folder).

    ``config.workers`` is raised to the total number of map replicas when lower, so the
    ingress keeps every replica busy.
    """
    from ray import serve

    if not maps:
        raise ValueError("build_application needs at least one map")
    localizer = LocalizerConfig() if localizer is None else localizer
    replica = serve.deployment(MapReplica)
    handles = {name: replica.options(name=f"map-{name}", **replicas.deployment_options())
               .bind(str(path), localizer, warm_up, max(1, round(replicas.num_cpus)))
               for name, path in maps.items()}
    total = replicas.most_replicas * len(maps)
    if config.workers < total:
        config = dataclasses.replace(config, workers=total)
    ingress = serve.deployment(_ingress_class()).options(
        name="ingress", num_replicas=1, ray_actor_options={"num_cpus": 0},
        max_ongoing_requests=config.max_queue + config.max_waiting + 32)
    return ingress.bind(config, **handles)


def run(maps: Mapping[str, Path], config: ServiceConfig, localizer: LocalizerConfig,
        replicas: ReplicaOptions, *, address: str | None, host: str, port: int,
        warm_up: bool = True) -> None:
    """Start (or join, with ``address``) a Ray instance, deploy :func:`build_application`
    with Serve's HTTP proxy on ``host:port``, and block until interrupted or terminated."""
    import signal

    import ray
    from ray import serve

    def terminate(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, terminate)
    ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
    try:
        serve.start(http_options={"host": host, "port": port})
        serve.run(build_application(maps, config, localizer, replicas, warm_up=warm_up),
                  name=APP_NAME, route_prefix="/")
        logger.info("Ray Serve: %d map(s), %d replica(s) each, on http://%s:%d", len(maps),
                    replicas.most_replicas, host, port)
        threading.Event().wait()
    except KeyboardInterrupt:
        logger.info("shutting down Ray Serve")
    finally:
        serve.shutdown()
        ray.shutdown()
