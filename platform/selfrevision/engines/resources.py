"""What one replica of a model reserves from Ray, for every engine.

The actor pool (``pipelines.actor_pool``) asks Ray Data for these resources per replica, and the
preflight (``selfrevision.preflight``) checks the same figures against the machine or cluster
before Ray starts, so both read them here: in the engine layer, below the job contract and the
pipelines, from the model's config alone (nothing here loads an engine).
"""

from __future__ import annotations

import functools
from typing import Any

from selfrevision.config.schema import ModelConfig


def ray_resources(model: ModelConfig) -> dict[str, Any]:
    """``map_batches`` keyword arguments (``num_cpus``, ``num_gpus``, ...) for one replica of ``model``.

    vLLM on GPUs: one GPU per tensor-parallel shard. With the default executor (vLLM picks its
    multiprocessing workers) the replica actor itself holds ``tensor_parallel_size`` GPUs, Ray
    makes exactly those visible to it, and vLLM's workers run on them: a 72B model with
    ``tensor_parallel_size: 4`` takes a 4-GPU slot on one node. With ``tensor_parallel_size: 1`` an
    explicit fractional ``num_gpus`` (e.g. 0.5 with ``gpu_memory_utilization: 0.45``) packs two
    replicas per GPU. With ``distributed_executor_backend: ray`` the actor holds no GPU: each
    replica gets its own placement group of one ``{GPU: 1, CPU: 1}`` bundle per shard (created
    by Ray Data through ``ray_remote_args_fn`` when the actor starts), the actor is scheduled
    into it and vLLM's Ray workers take its bundles (``placement_group_capture_child_tasks``).
    Other engines and the CPU build of vLLM use the model's ``num_gpus`` / no GPU.
    """
    resources: dict[str, Any] = {"num_cpus": model.num_cpus, "num_gpus": model.num_gpus}
    if model.engine != "vllm":
        return resources
    settings = model.vllm.for_device()
    tp = settings.tensor_parallel_size
    if settings.device == "cpu":
        resources["num_gpus"] = 0
    elif settings.distributed_executor_backend == "ray":
        resources["num_gpus"] = 0
        resources["ray_remote_args_fn"] = functools.partial(placement_group_args, tp)
    elif tp > 1 or not 0 < model.num_gpus < 1:
        resources["num_gpus"] = tp
    return resources


def placement_group_args(tensor_parallel_size: int) -> dict[str, Any]:
    """Remote args scheduling one replica into a fresh placement group with a GPU bundle per shard."""
    import ray
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    group = ray.util.placement_group([{"GPU": 1, "CPU": 1}] * tensor_parallel_size, strategy="STRICT_PACK")
    return {"scheduling_strategy": PlacementGroupSchedulingStrategy(
        group, placement_group_capture_child_tasks=True)}
