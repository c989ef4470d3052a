"""How one model's replicas become a Ray Data actor pool: size, concurrency, queue depth, resources.

The distill and prepare pipelines both run a model as ``map_batches(SomeActor, **model_pool(m))``,
so a model config means the same placement in every job:

- ``replicas: n`` is a fixed pool, ``replicas: [min, max]`` Ray Data's autoscaling pool (it adds
  actors while input queues and the cluster has room for them, and removes idle ones);
- ``max_concurrent_batches`` becomes the actor's Ray Core ``max_concurrency``: an actor whose
  ``__call__`` is a coroutine runs that many batches at once on its event loop (Ray Data LLM's
  processors do the same); a synchronous actor still runs one batch at a time and only overlaps
  moving the others in and out;
- ``max_tasks_in_flight`` is how many batches Ray Data queues on a replica; unset, Ray's default is
  twice the actor's concurrency, which keeps every concurrent slot fed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import ray.data

from selfrevision.config.schema import ModelConfig
from selfrevision.engines.base import Engine
from selfrevision.engines.resources import ray_resources

# What a pipeline's model actors build their engine with (default ``build_engine``; benchmarks
# pass an engine double).
EngineFactory = Callable[[ModelConfig], Engine]


def model_pool(model: ModelConfig) -> dict[str, Any]:
    """``map_batches`` keyword arguments for ``model``'s pool: ``compute`` plus its Ray resources."""
    low, high = model.replica_range
    compute = ray.data.ActorPoolStrategy(
        min_size=low,
        max_size=high,
        max_tasks_in_flight_per_actor=model.max_tasks_in_flight,
        max_concurrent_calls_per_actor=model.max_concurrent_batches,
    )
    return {"compute": compute, **ray_resources(model)}
