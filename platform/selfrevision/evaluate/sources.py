"""Evaluation sets and the plans compared on them.

An *example* is identified by the content of its image and its request
(:func:`selfrevision.data.pairs.example_id` over a digest of the image file's bytes), never by a
path or a row number: plans produced by different jobs, on different machines, from copies of
the same data join on the same key.

An evaluation set is read from distill run directories (the examples of every model's shards,
merged) or from a pairs file (the Places CSV, the simulation set, block / hamster CSVs, any
pairs parquet). A *plan source* maps the set's example keys to plans:

- ``distill``: a column (``p0``, ``final_plan``) of ``<run>/<model>/shards``, optionally one
  strategy; rows whose ``error`` is set have no plan. Extra inference calls per example (+#Inf) are
  the row's calls beyond the base plan, counted from its trace (best-of-N: 5 samples + 1
  selection = 6); without a trace, ``n_calls`` minus one (``calls_per_example`` of the model's
  ``summary.json`` when the shards lack ``n_calls``).
- ``generate``: plans a model writes now (GPT-4o, a few-shot baseline), through any engine.
- ``checkpoint``: plans of a trained checkpoint, prompted as ``<checkpoint>/selfrevision.json``
  records (``prompt_format`` ``bare_request`` or ``planning_instruction`` with its ``prompt_id``,
  default ``initial_plan``; ``system_prompt``; the request stripped, as the train job strips it),
  its images at the pixel budget recorded there.

Both decode as the source says (greedy by default; ``conf/paper/evaluate.yaml``'s ``sft`` source
samples as main_sft.py's final test did) and keep the plan parsed with
:func:`~selfrevision.prompts.parse_plan` or, with ``plan_text: raw``, the reply as decoded.

Generated plans are cached like judgments, so a rerun judges the very same plans again.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
from PIL import Image

from selfrevision.budget import Admission
from selfrevision.config.schema import ModelConfig
from selfrevision.data.images import ImageError, decode_image, read_image_bytes
from selfrevision.data.inputs import read_pairs_frame
from selfrevision.data.pairs import example_id
from selfrevision.distill.records import shard_columns
from selfrevision.distill.results import count_extra_calls
from selfrevision.engines import SamplingParams
from selfrevision.engines.asker import Asker, Query
from selfrevision.engines.lru import LRU
from selfrevision.errors import ConfigError
from selfrevision.evaluate.cache import RecordCache, batch_folder, cache_key
from selfrevision.evaluate.config import (
    CheckpointSource,
    DatasetConfig,
    DistillSource,
    GenerateSource,
    SourceConfig,
)
from selfrevision.io import list_shards, read_shards
from selfrevision.prompts import ParseResult, get_prompt, parse_plan, system_prompt_text
from selfrevision.train.records import METADATA_FILE, PROMPT_FORMATS, read_metadata

log = logging.getLogger(__name__)

# How the paper's tables name the distill strategies.
STRATEGY_LABELS = {
    "crv": "SelfReVision",
    "crv_reference": "SelfReVision (reference)",
    "cr": "CR",
    "rv": "RV",
    "r": "R",
    "cr_reference": "CR (reference)",
    "rv_reference": "RV (reference)",
    "r_reference": "R (reference)",
    "best_of_n": "Best-of-N",
    "p0_fewshot": "Few-shot p0",
    "p0": "p0",
}


# The distill shard columns a source reads plans from, and those that locate its image (either).
PLAN_COLUMNS = shard_columns("request", "p0", "final_plan")
IMAGE_COLUMNS = shard_columns("image_path", "image_bytes")


@dataclass(frozen=True)
class Example:
    key: str
    request: str
    image_path: str | None
    # Digest of the image file's bytes (``None``: a text-only example).
    image_id: str | None


class ImageStore:
    """Image digests by path (each file read once per run) and the way back from a digest to the
    picture, for every evaluation set of a run."""

    def __init__(self) -> None:
        # Digests by path (or embedded bytes), unbounded: the rows of every distill run of a set are
        # keyed again when a source reads them.
        self._ids: LRU[Any, str] = LRU(None)
        self._sources: dict[str, tuple[str | None, bytes | None]] = {}

    def identify(self, path: str | None, data: bytes | None) -> str:
        """The digest of an image; raises :class:`ImageError` if it is unreadable or corrupt."""
        return self._ids.get(data if data is not None else path, lambda: self._register(path, data))

    def _register(self, path: str | None, data: bytes | None) -> str:
        blob = data if data is not None else read_image_bytes(path)
        decode_image(blob)  # refuse a corrupt image now, not in the middle of judging
        image_id = hashlib.blake2b(blob, digest_size=16).hexdigest()
        self._sources.setdefault(image_id, (path, data))
        return image_id

    def data(self, image_id: str) -> bytes:
        """The image's bytes as stored (what the published judge sent GPT-4o)."""
        path, data = self._sources[image_id]
        return data if data is not None else read_image_bytes(path)

    def load(self, image_id: str) -> Image.Image:
        return decode_image(self.data(image_id))


@dataclass
class EvalSet:
    name: str
    examples: dict[str, Example]
    images: ImageStore
    image_root: str | None = None
    distill_runs: list[str] = field(default_factory=list)
    # Examples dropped while reading, by reason (an unreadable image, ...).
    skipped: Counter = field(default_factory=Counter)
    _rows: dict[str, dict[str, pd.DataFrame]] = field(default_factory=dict, repr=False)

    def models(self, runs: list[str] | None = None) -> dict[str, pd.DataFrame]:
        """Shard rows per model of ``runs`` (default: this set's distill runs), with their example
        ``key``, restricted to this set's examples."""
        merged: dict[str, list[pd.DataFrame]] = {}
        for run in runs or self.distill_runs:
            if run not in self._rows:
                self._rows[run] = {m: self.key_rows(f) for m, f in read_distill_run(run).items()}
            for model, frame in self._rows[run].items():
                merged.setdefault(model, []).append(frame[frame["key"].isin(self.examples.keys())])
        return {m: pd.concat(fs, ignore_index=True) for m, fs in merged.items()}

    def key_rows(self, frame: pd.DataFrame, register: bool = False) -> pd.DataFrame:
        """``frame`` with each row's example ``key``; rows whose image cannot be read are dropped
        (counted in :attr:`skipped` when ``register``, which also adds the rows' examples)."""
        keys: list[str | None] = []
        embedded = "image_bytes" in frame
        for row in frame.itertuples(index=False):
            raw_path = getattr(row, "image_path", None)
            path = (
                _resolve_path(raw_path, self.image_root) if isinstance(raw_path, str) and raw_path else None
            )
            data = getattr(row, "image_bytes", None) if embedded else None
            image_id = None
            if path is not None or data is not None:
                try:
                    image_id = self.images.identify(path, data)
                except ImageError as exc:
                    if register:
                        log.warning("skipping %s: %s", path or "<embedded image>", exc)
                        self.skipped[f"image_{exc.reason}"] += 1
                    keys.append(None)
                    continue
            request = str(row.request)
            key = example_id(image_id or "", request)
            if register and key not in self.examples:
                self.examples[key] = Example(key, request, path, image_id)
            keys.append(key)
        keyed = frame.assign(key=keys)
        return keyed[keyed["key"].notna()]


def is_distill_run(path: str) -> bool:
    root = Path(path)
    return root.is_dir() and any(p.is_dir() for p in root.glob("*/shards"))


def read_distill_run(run: str) -> dict[str, pd.DataFrame]:
    """Every model's shard rows of a distill run directory, with ``calls_per_example`` from the
    model's ``summary.json`` standing in for ``n_calls`` when the rows lack it."""
    root = Path(run)
    if not is_distill_run(run):
        raise ConfigError(f"{run!r} is not a distill run directory (no <model>/shards/ inside)")
    models = {}
    for shards in sorted(root.glob("*/shards")):
        if not list_shards(str(shards)):
            continue
        frame = read_shards(str(shards)).to_pandas()
        missing = set(PLAN_COLUMNS) - set(frame.columns)
        if missing or not set(IMAGE_COLUMNS) & set(frame.columns):
            raise ConfigError(f"{shards}: distill shards lack columns {sorted(missing) or ['image_path']}")
        if "n_calls" not in frame:
            frame["n_calls"] = _summary_calls(shards.parent / "summary.json")
        models[shards.parent.name] = frame
    return models


def _extra_calls(trace: str | None, n_calls: float) -> float:
    """+#Inf of one row: its calls beyond the base plan, read from the row's trace; a row without
    one (older shards) counts every call but one."""
    steps = json.loads(trace) if isinstance(trace, str) else []
    if not steps:
        return float(n_calls) - 1.0
    return float(count_extra_calls(step.get("stage") for step in steps))


def _summary_calls(path: Path) -> float | None:
    if not path.is_file():
        return None
    value = json.loads(path.read_text()).get("calls_per_example")
    if isinstance(value, dict):
        value = value.get("mean")
    return float(value) if isinstance(value, int | float) else None


def _resolve_path(path: str, image_root: str | None) -> str:
    if image_root and not path.startswith("/") and "://" not in path:
        return str(Path(image_root) / path)
    return path


def load_evalset(cfg: DatasetConfig, images: ImageStore) -> EvalSet:
    """Read a dataset's examples (``limit``: the first N, in key order for distill runs)."""
    inputs = cfg.inputs
    runs = [i for i in inputs if is_distill_run(i)]
    if runs and len(runs) != len(inputs):
        raise ConfigError(f"dataset {cfg.name!r}: mix of distill run directories and pairs files in input")
    if len(inputs) > 1 and not runs:
        raise ConfigError(f"dataset {cfg.name!r}: several inputs must all be distill run directories")
    if runs:
        evalset = EvalSet(cfg.name, {}, images, image_root=cfg.image_root, distill_runs=runs)
        for run in runs:
            for frame in read_distill_run(run).values():
                evalset.key_rows(frame, register=True)
        keys = sorted(evalset.examples)
    else:  # read_pairs_frame already resolved CSV image paths against image_root
        evalset = EvalSet(cfg.name, {}, images)
        evalset.key_rows(read_pairs_frame(inputs[0], cfg.image_root), register=True)
        keys = list(evalset.examples)
    if cfg.limit:
        keys = keys[: cfg.limit]
    evalset.examples = {k: evalset.examples[k] for k in keys}
    if not evalset.examples:
        raise ConfigError(f"dataset {cfg.name!r}: no readable examples in {inputs}")
    return evalset


@dataclass
class PlanSet:
    """One source's plans on one evaluation set."""

    label: str
    group: str
    plans: dict[str, str]
    # Extra inference calls per example beyond one generation (distill loops), when known.
    extra_calls: dict[str, float] = field(default_factory=dict)
    # Examples the source has a row for but no plan (the distill row failed, generation failed).
    errors: int = 0
    # What generating the plans cost in this run (None: no priced calls were made).
    cost_usd: float | None = None


def parse_source_ref(ref: str, sources: dict[str, SourceConfig]) -> SourceConfig:
    """A named source, or ``<model>:<column>[@<strategy>]`` of the dataset's distill shards."""
    if ref in sources:
        return sources[ref]
    if ":" in ref:
        model, rest = ref.split(":", 1)
        plan, _, strategy = rest.partition("@")
        return DistillSource(model=model, plan=plan or "final_plan", strategy=strategy or None)
    raise ConfigError(
        f"unknown plan source {ref!r}: declare it under sources, or write <model>:<column>"
        f"[@<strategy>] for a column of the dataset's distill shards (sources: {sorted(sources)})"
    )


def distill_plans(source: DistillSource, evalset: EvalSet) -> PlanSet | None:
    """The source's column on ``evalset``; ``None`` when its runs have no such model."""
    frame = evalset.models(source.runs or None).get(source.model)
    if frame is None:
        return None
    if source.plan not in frame:
        raise ConfigError(f"distill model {source.model!r} has no column {source.plan!r}")
    strategies = sorted(frame["strategy"].dropna().unique()) if "strategy" in frame else []
    if source.strategy is not None:
        if source.strategy not in strategies:
            raise ConfigError(
                f"distill model {source.model!r} has no strategy {source.strategy!r} (found: {strategies})"
            )
        frame = frame[frame["strategy"] == source.strategy]
    if frame["key"].duplicated().any():
        raise ConfigError(
            f"distill model {source.model!r} has several rows per example (strategies "
            f"{strategies}); name one: {source.model}:{source.plan}@<strategy>"
        )
    failed = frame["error"].notna() if "error" in frame else pd.Series(False, index=frame.index)
    failed |= frame[source.plan].isna()
    good = frame[~failed]
    plans = dict(zip(good["key"], good[source.plan].astype(str), strict=True))
    extra: dict[str, float] = {}
    if source.plan == "p0":
        extra = dict.fromkeys(plans, 0.0)
    elif good["n_calls"].notna().all():
        traces = good["trace"] if "trace" in good else [None] * len(good)
        extra = {k: _extra_calls(t, n) for k, t, n in zip(good["key"], traces, good["n_calls"], strict=True)}
    strategy = source.strategy or (strategies[0] if len(strategies) == 1 else None)
    default_label = "p0" if source.plan == "p0" else STRATEGY_LABELS.get(strategy, strategy or source.plan)
    return PlanSet(source.label or default_label, source.model, plans, extra, errors=int(failed.sum()))


def _read_checkpoint_meta(path: str) -> tuple[dict[str, Any], str]:
    try:
        meta, stamp = read_metadata(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"checkpoint {path!r}: cannot read {METADATA_FILE} ({exc})") from None
    if meta.get("prompt_format") not in PROMPT_FORMATS:
        raise ConfigError(
            f"checkpoint {path!r}: {METADATA_FILE} prompt_format must be one of {PROMPT_FORMATS}"
        )
    return meta, stamp


def model_identity(model: ModelConfig) -> dict[str, Any]:
    """What names a model in a cache key: its path and engine (and the server an openai one asks)."""
    identity = {"model": model.path, "engine": model.engine}
    if model.engine == "openai":
        identity["base_url"] = model.openai.base_url
    return identity


def _parsed_plan(text: str) -> ParseResult:
    """A generated plan as the cache stores it: whatever the model wrote counts."""
    return ParseResult({"plan": parse_plan(text).value}, True, "plan")


def _raw_plan(text: str) -> ParseResult:
    return ParseResult({"plan": text}, True, "raw")


def trained_budget(model: ModelConfig, meta: dict[str, Any]) -> ModelConfig:
    """``model`` with the pixel budget its checkpoint was trained with (``selfrevision.json``),
    except where ``model.local`` sets one itself."""
    trained = {key: meta[key] for key in ("max_pixels", "min_pixels")
               if meta.get(key) is not None and key not in model.local.model_fields_set}
    return model.model_copy(update={"local": model.local.model_copy(update=trained)}) if trained else model


def generated_plans(
    source: GenerateSource | CheckpointSource,
    name: str,
    evalset: EvalSet,
    cache: RecordCache,
    budget: Admission | None = None,
) -> PlanSet:
    """Plans written by the source's model for every example of ``evalset`` (cached; at most the
    model's ``batch_size`` examples asked at once)."""
    model = source.model
    if isinstance(source, CheckpointSource):
        meta, stamp = _read_checkpoint_meta(model.path)
        planning = meta["prompt_format"] == "planning_instruction"
        instruction = get_prompt(meta.get("prompt_id") or "initial_plan") if planning else None
        system_prompt = meta.get("system_prompt")
        model = trained_budget(model, meta)
        identity = {"checkpoint": model.path, "meta": meta, "stamp": stamp}
    else:
        instruction, system_prompt = get_prompt(source.prompt), system_prompt_text(source.system_prompt)
        identity = {**model_identity(model), "prompt": instruction.id, "system": system_prompt}
    if model.engine != "openai":
        local = model.local
        identity.update(max_pixels=local.max_pixels, min_pixels=local.min_pixels,
                        generation_defaults=local.generation_defaults)
    sampling = SamplingParams(temperature=source.temperature, top_p=source.top_p, max_tokens=source.max_tokens)
    queries = {}
    for example in evalset.examples.values():
        request = example.request.strip() if isinstance(source, CheckpointSource) else example.request
        text = instruction.render(user_input=request) if instruction else request
        key = cache_key(
            kind="plan",
            example=example.key,
            temperature=source.temperature,
            top_p=source.top_p,
            max_tokens=source.max_tokens,
            plan_text=source.plan_text,
            **identity,
        )
        queries[example.key] = Query(key, text, example.image_id, system_prompt=system_prompt)
    asker = Asker.for_model(model, sampling, cache=cache, load_image=evalset.images.load,
                            batch_stage=f"plans-{name}", batch_folder=batch_folder(cache))
    asker.budget = budget  # the job's cap admits each uncached plan query (a refused one: no plan, asked on rerun)
    try:
        answers = asker.ask(list(queries.values()), _raw_plan if source.plan_text == "raw" else _parsed_plan)
    finally:
        asker.close()
    plans = {k: answers[q.key].value["plan"] for k, q in queries.items() if answers[q.key].error is None}
    log.info("source %s on %s: %d plans (%d new calls)", name, evalset.name, len(plans), asker.calls)
    return PlanSet(
        source.label or name,
        model.name or name,
        plans,
        dict.fromkeys(plans, 0.0),
        errors=len(queries) - len(plans),
        cost_usd=asker.cost_usd,
    )
