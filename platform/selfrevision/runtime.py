"""The contract every job in ``jobs/`` follows.

A job is ``python jobs/<name>.py [config=FILE] [key=value ...]``. It reads ``conf/<name>.yaml``,
applies the overrides, validates them, and runs in ``<output_dir>/<run_name>/`` where it writes the
resolved ``config.yaml`` first and ``summary.json`` last. Exit codes: 0 success, 2 configuration or
input error (a one-line reason, no traceback), 1 any other failure (``summary.json`` then records
``status: failed`` and the error), 3 the job's ``budget.max_cost_usd`` was spent (``status:
budget_exhausted``; what was admitted is written, a rerun with a larger budget goes on). With
``estimate=true`` the job runs on a sample in a scratch folder instead and writes only
``estimate.json`` (:func:`run_estimate`).

``output_dir`` may be an object store (``s3://bucket/runs``) for the jobs whose outputs are
shards and small files (distill, prepare): every node's actors then write there directly, so a
multi-node cluster needs no shared volume. What must sit on a local disk (W&B's offline files)
goes to a local working folder.
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel

from selfrevision.budget import estimate_line, project
from selfrevision.config.help import job_defaults, render_help
from selfrevision.config.loader import config_yaml, load_config
from selfrevision.config.schema import JobConfig, SpendingControls
from selfrevision.errors import ConfigError
from selfrevision.io.atomic import write_json_atomic, write_text_atomic
from selfrevision.io.filesystems import is_remote, join_uri
from selfrevision.paths import conf_dir
from selfrevision.preflight import check_local_resources, preflight, wait_for_resources

C = TypeVar("C", bound=BaseModel)
log = logging.getLogger("selfrevision")
BUDGET_EXHAUSTED_EXIT = 3

@dataclass
class RunContext:
    """Where a run writes, and when it started.

    ``location`` is the run's folder as configured, a local path or an object-store URI; write
    outputs to :meth:`uri`. ``run_dir`` is always a local folder: the run's own when ``location``
    is local, else a local working folder for what only a local disk can hold.
    """

    run_dir: Path
    started: float
    location: str | None = None

    def path(self, *parts: str) -> Path:
        return self.run_dir.joinpath(*parts)

    def uri(self, *parts: str) -> str:
        return join_uri(self.location or str(self.run_dir), *parts)


def setup_logging() -> None:
    logging.basicConfig(
        level=os.environ.get("SELFREVISION_LOG_LEVEL", "INFO"),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def run_job(
    job: str,
    schema: type[C],
    main: Callable[[C, RunContext], dict[str, Any]],
    argv: list[str] | None = None,
    *,
    object_store_output: bool = False,
    report: bool = True,
) -> int:
    """Load the config, prepare the run directory, call ``main`` and write the summary.

    ``object_store_output``: the job writes its outputs through :meth:`RunContext.uri` only, so
    ``output_dir`` may be an object store. ``report=False``: the job has no ``report.html`` (export).
    """
    setup_logging()
    args = list(sys.argv[1:] if argv is None else argv)
    if any(a in HELP_WORDS for a in args):
        return _print_help(job, schema, args)
    try:
        show_only = _take_print_config(args)
        cfg = load_config(schema, conf_dir() / f"{job}.yaml", args)
        if show_only:
            print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="")
            return 0
        estimating = isinstance(cfg, SpendingControls) and cfg.estimate.enabled
        ctx = _open_run(cfg, job, object_store_output, write_config=not estimating)
    except ConfigError as exc:
        print(f"{job}: {exc}", file=sys.stderr)
        return 2
    if estimating:
        return run_estimate(job, main, cfg, ctx)
    summary, code = _call_main(job, main, cfg, ctx)
    return _close_run(job, ctx, summary, code, report)


def _open_run(cfg: BaseModel, job: str, object_store_output: bool, write_config: bool = True) -> RunContext:
    """The run's folder, created, with the resolved ``config.yaml`` in it: written first, so a run that
    fails at once still says what it was asked (an estimate leaves an earlier run's config as it is). A
    folder the job cannot write to is the user's to fix."""
    output_dir, run_name = str(getattr(cfg, "output_dir", "runs")), str(getattr(cfg, "run_name", job))
    location = join_uri(output_dir, run_name)
    if is_remote(output_dir) and not object_store_output:
        raise ConfigError(f"output_dir={output_dir!r}: this job writes into a local or mounted folder "
                          "(object-store output_dir: the distill and prepare jobs)")
    # A remote run's local working folder, one per location (two buckets may hold the same run name).
    run_dir = Path(location) if not is_remote(output_dir) else \
        Path(tempfile.gettempdir()) / "selfrevision-runs" / hashlib.sha1(location.encode()).hexdigest()[:12] / run_name
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        if write_config:
            write_text_atomic(join_uri(location, "config.yaml"), config_yaml(cfg))
    except OSError as exc:  # no such bucket, no credentials, read-only volume, ...
        raise ConfigError(f"cannot write to output_dir={output_dir!r}: {exc}") from exc
    return RunContext(run_dir=run_dir, started=time.time(), location=location)


def _call_main(job: str, main: Callable[[C, RunContext], dict[str, Any]], cfg: C,
               ctx: RunContext) -> tuple[dict[str, Any], int]:
    """The job's summary and exit code: ``main``'s figures and ``ok``, or how it failed, as the contract
    says (2 for what the user can fix, 1 otherwise). The up-front checks run first, before Ray starts."""
    summary: dict[str, Any] = {"job": job, "run_dir": ctx.location}
    try:
        if isinstance(cfg, JobConfig):  # fail fast: before Ray starts or a model loads
            preflight(cfg)
            if ray_address(cfg.ray.address) == "local":
                check_local_resources(cfg)
        summary.update(main(cfg, ctx) or {})
        # Every job says what its model calls cost (selfrevision.cost); null: no priced call was made.
        summary.setdefault("cost_usd", None)
        if (summary.get("budget") or {}).get("exhausted"):
            summary["status"] = "budget_exhausted"
            print(f"{job}: budget of ${summary['budget']['max_cost_usd']} spent (${summary['cost_usd']}); "
                  "rerun with a larger budget.max_cost_usd to go on", file=sys.stderr)
            return summary, BUDGET_EXHAUSTED_EXIT
        summary["status"] = "ok"
        return summary, 0
    except ConfigError as exc:
        summary.update(status="config_error", error=str(exc))
        print(f"{job}: {exc}", file=sys.stderr)
        return summary, 2
    except KeyboardInterrupt:
        summary.update(status="interrupted")
        return summary, 1
    except Exception as exc:  # the job failed: keep the reason beside the outputs
        traceback.print_exc()
        summary.update(status="failed", error=f"{type(exc).__name__}: {exc}")
        return summary, 1


def _close_run(job: str, ctx: RunContext, summary: dict[str, Any], code: int, report: bool = True) -> int:
    """``summary.json`` last (its presence says the run ended), the run's report, and the one line saying
    where the outputs are; the exit code, made a failure when the summary could not be written."""
    summary["started_at"] = ctx.started  # UNIX seconds: what a report counts as this start's
    summary["wall_time_s"] = round(time.time() - ctx.started, 3)
    location = ctx.uri()
    try:
        write_json_atomic(join_uri(location, "summary.json"), summary)
    except OSError as exc:  # the store refused the last write: say so, the outputs are still there
        print(f"{job}: could not write summary.json to {location}: {exc}", file=sys.stderr)
        return code or 1
    if report and summary["status"] != "config_error":  # nothing ran: nothing to report
        write_run_report(job, location)
    print(f"{job}: {summary['status']}; outputs in {location if is_remote(location) else ctx.run_dir.resolve()}")
    return code


def run_estimate(job: str, main: Callable[[C, RunContext], dict[str, Any]], cfg: C, ctx: RunContext) -> int:
    """``estimate=true``: ``main`` runs on its seeded sample in a scratch folder (tracking off), its
    summary's ``estimate`` (the usages its budget recorded, how many inputs it sampled of how many) is
    projected to the whole input (:func:`selfrevision.budget.project`), written to ``estimate.json``
    in the run folder and printed; nothing else of the run folder changes."""
    cfg = cfg.model_copy(deep=True)
    cfg.wandb.mode = "disabled"
    with tempfile.TemporaryDirectory(prefix=f"selfrevision-{job}-estimate-") as scratch:
        started = time.time()
        summary, code = _call_main(job, main, cfg, RunContext(run_dir=Path(scratch), started=started))
        wall = time.time() - started
    if code:  # said already, as for any run
        return code
    if "estimate" not in summary:
        print(f"{job}: no estimate: nothing to sample (no input left, or evaluate's suite is not judge)",
              file=sys.stderr)
        return 2
    sample = summary["estimate"]
    active = min(sample["active_s"], wall)
    projected = {"job": job, "unit": sample["unit"], **project(sample["items"], sample["population"],
                                                                sample["sampled"], active, cfg.seed,
                                                                fixed_s=wall - active)}
    write_json_atomic(ctx.uri("estimate.json"), projected)
    print(estimate_line(job, projected))
    print(f"{job}: estimate written to {ctx.uri('estimate.json')}")
    return 0


def write_run_report(job: str, location: str) -> None:
    """``report.html`` beside the summary; a report that fails is a warning, never the job's failure."""
    try:
        from selfrevision.report import write_report

        write_report(location)
    except Exception as exc:  # the run's outputs stand without their report
        log.warning("%s: report.html not written (%s: %s); rebuild it with `python -m selfrevision.report %s`",
                    job, type(exc).__name__, exc, location)


HELP_WORDS = ("--help", "-h", "help")


def _print_help(job: str, schema: type[BaseModel], args: list[str]) -> int:
    """``--help [SECTION]``: the schema's keys with the job's defaults (see :mod:`selfrevision.config.help`)."""
    at = next(i for i, a in enumerate(args) if a in HELP_WORDS)
    section = args[at + 1] if at + 1 < len(args) and "=" not in args[at + 1] else None
    try:
        print(render_help(job, schema, job_defaults(job, schema), section))
    except ConfigError as exc:
        print(f"{job}: {exc}", file=sys.stderr)
        return 2
    return 0


def _take_print_config(args: list[str]) -> bool:
    """Remove ``print_config[=BOOL]`` from ``args`` (an instruction to the runner, not a config key);
    a value that is not a boolean is a :class:`ConfigError`, as for any key."""
    found = [a for a in args if a.split("=", 1)[0].lstrip("-") == "print_config"]
    for arg in found:
        args.remove(arg)
    if not found:
        return False
    text = found[-1].partition("=")[2]
    try:
        value = yaml.safe_load(text) if text else True
    except yaml.YAMLError:
        value = None
    if value not in (True, False):  # YAML's booleans, and 1 / 0
        raise ConfigError(f"key 'print_config': got {text!r}; expected true or false")
    return bool(value)


def ray_address(configured: str | None) -> str:
    """The cluster a job's driver joins: ``ray.address`` when set (``auto`` = the cluster ``ray start``
    left running here, or an address), else ``RAY_ADDRESS`` (``ray job submit`` sets it), else
    ``local``: a new in-process instance. Ray's own ``address=None`` would instead join whatever
    cluster was last started on the machine, so a local run never passes it."""
    return configured or os.environ.get("RAY_ADDRESS") or "local"


def start_local_ray(num_cpus: int | None, *, include_dashboard: bool = False, log_to_driver: bool = True,
                    **options: Any) -> None:
    """A new single-machine Ray instance whose every server listens on 127.0.0.1 only.

    Ray binds its servers (GCS, raylet, object manager, core workers, agents, metrics) on loopback
    only when the node's address is loopback, but rewrites ``127.0.0.1`` given as ``_node_ip_address``
    into the host's network address so that other machines can join. Its switch for a machine that
    runs no multi-node cluster (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read once when ray is
    imported) makes the node address loopback instead; it is turned on here for this start only, so
    a later ``ray.init`` that joins a cluster is unaffected. A new ``ray.init`` instance sends no
    usage report (Ray turns usage stats off for it); its dashboard still asks the cloud metadata
    addresses once which cloud it runs on, which Ray has no switch for. ``options`` go to
    ``ray.init`` as they are.
    """
    import ray
    from ray._private import ray_constants

    multi_node = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=include_dashboard,
                 log_to_driver=log_to_driver, **options)
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = multi_node


def init_ray(cfg: JobConfig) -> None:
    """Start or join Ray as :func:`ray_address` says (a new local instance, on 127.0.0.1 only, gets
    ``ray.num_cpus`` and ``ray.include_dashboard``); Ray Data's own progress bars are off (jobs show one)."""
    import ray
    from ray.data import DataContext

    if not ray.is_initialized():
        address = ray_address(cfg.ray.address)
        if address == "local":
            start_local_ray(cfg.ray.num_cpus, include_dashboard=cfg.ray.include_dashboard)
        else:
            ray.init(address=address, log_to_driver=True)
            wait_for_resources(cfg, cfg.ray.resource_wait_s)  # a local instance was checked before it started
    DataContext.get_current().enable_progress_bars = False
