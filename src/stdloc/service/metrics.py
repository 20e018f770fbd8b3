"""The service's Prometheus metrics, in a registry of their own (no global state)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["STAGE_BUCKETS", "ServiceMetrics"]

#: Histogram buckets of request and stage latencies (seconds).
STAGE_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class ServiceMetrics:
    """The app's Prometheus metrics, in a registry of its own."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("stdloc_requests", "HTTP requests by endpoint and status",
                                ["endpoint", "status"], registry=self.registry)
        self.latency = Histogram("stdloc_request_seconds", "request latency by endpoint",
                                 ["endpoint"], buckets=STAGE_BUCKETS, registry=self.registry)
        self.stages = Histogram("stdloc_stage_seconds", "localization time per pipeline stage",
                                ["stage"], buckets=STAGE_BUCKETS, registry=self.registry)
        self.localizations = Counter("stdloc_localizations", "localizations by map and outcome",
                                     ["map", "success"], registry=self.registry)
        self.queue = Gauge("stdloc_queue_depth", "localizations admitted (running or waiting "
                           "for a worker)", registry=self.registry)
        self.waiting = Gauge("stdloc_admission_waiting", "requests waiting for admission "
                             "(bodies not read)", registry=self.registry)
        self.refused = Counter("stdloc_refused", "requests refused with 503 (overloaded)",
                               registry=self.registry)
        self.timeouts = Counter("stdloc_timeouts", "requests answered 504; their "
                                "localizations were cancelled", registry=self.registry)
        self.cancelled = Counter("stdloc_cancelled", "localizations stopped at a stage "
                                 "boundary after their request timed out, by the stage they "
                                 "did not start", ["stage"], registry=self.registry)
        self.warm_up = Gauge("stdloc_warm_up_seconds", "seconds of each map's warm-up",
                             ["map"], registry=self.registry)
