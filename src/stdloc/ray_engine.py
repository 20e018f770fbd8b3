"""Ray as the engine when one machine is not enough (optional extra ``stdloc[ray]``).

:class:`RayEngine` runs jobs (a scene's mapping, a baseline's triangulation) as Ray tasks and
a query set as batches on an actor pool, one localizer per actor, loaded once. It serves
``stdloc bench RECIPE.toml --ray [ADDRESS]`` (:mod:`stdloc.bench`) and ``stdloc evaluate
--ray``; on a local instance (no address) or an existing cluster (``ray://host:10001`` or
``auto``). Paths are passed as they are: on a cluster, datasets and outputs must lie on a
file system every node sees.

**Same results as the serial run.** Every task and actor runs with the same number of torch
intra-op threads as the serial run (``threads``; floating-point reductions depend on it,
which moves a pose by ~1e-4 of the scene unit and can flip a RANSAC draw), requests that many
CPUs, and keeps the CPU-side seeds of the configs; rows are matched to queries by name, so
the order in which batches finish does not matter.

Ray is imported only when an engine is made; without it the error names the install command.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import torch

from stdloc.data.frames import Frame
from stdloc.threads import torch_threads

__all__ = ["RayEngine", "RayOptions", "require_ray"]

logger = logging.getLogger(__name__)

T = TypeVar("T")


def require_ray() -> Any:
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("--ray needs Ray: pip install 'stdloc[ray]'") from err
    return ray


@dataclass(frozen=True)
class RayOptions:
    """Where and how to run.

    Attributes:
        address: a cluster to join (``auto``, ``ray://host:10001``); None starts a local
            instance.
        num_cpus: CPUs of a local instance (None: all of this machine's).
        threads: torch intra-op threads, and CPUs requested, per task and actor (use the
            serial run's number for identical results).
        batch_size: queries per actor call.
        max_actors: actors per query set (None: as many as the cluster's CPUs allow).
    """

    address: str | None = None
    num_cpus: int | None = None
    threads: int = 1
    batch_size: int = 4
    max_actors: int | None = None

    def __post_init__(self) -> None:
        if self.threads < 1 or self.batch_size < 1:
            raise ValueError(f"RayOptions: threads and batch_size must be >= 1, got "
                             f"{self.threads} and {self.batch_size}")


def _run_job(job: Callable[[], T], threads: int) -> T:
    """A task's body: ``job()`` with the engine's thread count."""
    logging.basicConfig(level=logging.INFO)
    with torch_threads(threads):
        return job()


class _QueryWorker:
    """An actor holding one localizer; localizes batches of frames into evaluation rows."""

    def __init__(self, make_localizer: Callable[[], Any], threads: int) -> None:
        torch.set_num_threads(threads)
        self.localizer = make_localizer()

    def rows(self, frames: Sequence[Frame]) -> list[dict[str, Any]]:
        from stdloc.evaluate import localize_row

        return [localize_row(self.localizer, f) for f in frames]


class RayEngine:
    """Ray tasks for jobs, actor pools for query sets (module docstring)."""

    def __init__(self, options: RayOptions = RayOptions()) -> None:
        self.ray = require_ray()
        self.options = options
        self._started = False
        if not self.ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if options.address is None:
                kwargs["num_cpus"] = options.num_cpus
            self.ray.init(address=options.address, **kwargs)
            self._started = True
        resources = self.ray.cluster_resources()
        logger.info("Ray: %s CPUs, %s GPUs; %d threads per task", resources.get("CPU", 0),
                    resources.get("GPU", 0), options.threads)

    def run_jobs(self, jobs: Sequence[Callable[[], T]],
                 num_gpus: Sequence[float] | None = None) -> list[T]:
        """Run each (picklable) ``job()`` as a Ray task; their results in order.

        ``num_gpus[i]``: GPUs job ``i`` requests (default none).
        """
        ray = self.ray
        remote = ray.remote(_run_job)
        gpus = list(num_gpus) if num_gpus is not None else [0.0] * len(jobs)
        refs = [remote.options(num_cpus=self.options.threads, num_gpus=g).remote(
            job, self.options.threads) for job, g in zip(jobs, gpus, strict=True)]
        return list(ray.get(refs))

    def _num_actors(self, num_batches: int) -> int:
        cpus = self.ray.cluster_resources().get("CPU", 1.0)
        n = max(1, int(cpus // self.options.threads))
        if self.options.max_actors is not None:
            n = min(n, self.options.max_actors)
        return max(1, min(n, num_batches))

    def query_rows(self, make_localizer: Callable[[], Any], frames: Sequence[Frame],
                   num_gpus: float = 0.0) -> Iterator[dict[str, Any]]:
        """Evaluation rows of ``frames`` (:func:`stdloc.evaluate.localize_row`), localized
        in batches on an actor pool, each actor holding ``make_localizer()`` and requesting
        ``num_gpus``; rows arrive as batches finish (any order)."""
        from ray.util import ActorPool

        frames = list(frames)
        size = self.options.batch_size
        batches = [frames[i:i + size] for i in range(0, len(frames), size)]
        if not batches:
            return
        worker = self.ray.remote(num_cpus=self.options.threads, num_gpus=num_gpus)(_QueryWorker)
        actors = [worker.remote(make_localizer, self.options.threads)
                  for _ in range(self._num_actors(len(batches)))]
        logger.info("localizing %d queries in %d batches on %d actors", len(frames),
                    len(batches), len(actors))
        pool = ActorPool(actors)
        try:
            for rows in pool.map_unordered(lambda a, b: a.rows.remote(b), batches):
                yield from rows
        finally:
            for actor in actors:
                self.ray.kill(actor)

    def shutdown(self) -> None:
        """Stop the local instance this engine started (a joined cluster keeps running)."""
        if self._started and self.ray.is_initialized():
            self.ray.shutdown()
        self._started = False

    def __enter__(self) -> RayEngine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
