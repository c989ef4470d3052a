"""The dataset card: ``README.md`` with the Hub's YAML metadata, then what made the data.

The metadata is built as ``datasets`` builds it for ``push_to_hub``: a ``DatasetCardData`` filled by
``DatasetInfosDict.to_dataset_card_data`` (``dataset_info``: features, splits, sizes) and
``MetadataConfigs.to_dataset_card_data`` (``configs``: each split's ``data_files``), plus the license,
task category, size category and tags, and under ``selfrevision`` what the train job needs to
train on the folder as exported (its format, the prompt's metadata, the W&B artifact name:
:mod:`selfrevision.train.exported`). The text below it says what made the data: method and
strategy, model and engine, every prompt with its template id, the rule that chose the rows and the
split, the distill run's figures and resolved config, the platform's version and commit.
"""

from __future__ import annotations

from typing import Any

import yaml
from datasets import DatasetInfo, Features, SplitDict, SplitInfo
from datasets.info import DatasetInfosDict
from datasets.utils.metadata import MetadataConfigs
from huggingface_hub import DatasetCard, DatasetCardData

from selfrevision.export.config import ExportConfig
from selfrevision.export.provenance import RunProvenance, platform_version
from selfrevision.export.rows import ExportPlan
from selfrevision.tracking import export_artifact_name
from selfrevision.train.exported import CARD_KEY

SIZE_CATEGORIES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
                   (10_000_000, "1M<n<10M"), (100_000_000, "10M<n<100M"))
FORMAT_TEXT = {
    "sft": "TRL's conversational vision format: `images` (one image) and `messages` (the system turn, the user "
           "turn with its image placeholder and the request, the final plan as the assistant turn), the text the "
           "train job trains on.",
    "preference": "TRL's conversational preference format: `images`, `prompt` (system and user turns), `chosen` "
                  "(the final plan), `rejected` (p0, the first plan) for the examples the loop improved, and "
                  "`verify_margin` (log p(yes) - log p(no) of the verify call that preferred the final plan over p0; "
                  "null where the run did not score verify by log-probabilities).",
    "full": "Every column of the distill run's shards (`trace` and `flags` as their JSON text), the image in "
            "`images`.",
}


def size_category(n: int) -> str:
    return next((name for bound, name in SIZE_CATEGORIES if n < bound), "n>100M")


def card_data(features: Features, totals: dict[str, dict[str, int]], license_id: str, fmt: str,
              origin: dict[str, Any]) -> DatasetCardData:
    """The YAML metadata, as ``datasets`` writes it for a pushed dataset, and ``origin`` under :data:`CARD_KEY`."""
    splits = SplitDict()
    for split, figures in totals.items():
        splits.add(SplitInfo(name=split, num_bytes=figures["num_bytes"], num_examples=figures["examples"]))
    download = sum(f["parquet_bytes"] for f in totals.values())
    dataset = sum(f["num_bytes"] for f in totals.values())
    info = DatasetInfo(config_name="default", features=features, splits=splits, download_size=download,
                       dataset_size=dataset)
    data = DatasetCardData(license=license_id, task_categories=["image-text-to-text"],
                           size_categories=[size_category(sum(f["examples"] for f in totals.values()))],
                           tags=["robotics", "planning", "synthetic", "selfrevision", fmt], **{CARD_KEY: origin})
    DatasetInfosDict({"default": info}).to_dataset_card_data(data)
    MetadataConfigs({"default": {"data_files": [{"split": s, "path": f"data/{s}-*"} for s in totals]}}
                    ).to_dataset_card_data(data)
    return data


def _yaml_block(value: Any) -> str:
    text = value if isinstance(value, str) else yaml.safe_dump(value, sort_keys=False)
    return f"```yaml\n{text.rstrip()}\n```"


def _made_by(cfg: ExportConfig, plan: ExportPlan, run: RunProvenance) -> list[str]:
    model = run.model_entry(plan.model)
    system = run.system_prompt()
    strategy = model.get("strategy") or run.loop.get("strategy") or ", ".join(map(str, plan.strategies))
    lines = ["## How it was made", "",
             f"- Method: SelfReVision (criticize, revise, verify), strategy `{strategy}`",
             f"- Model: `{plan.model}` (`{model.get('path', 'unknown')}`), engine `{model.get('engine', 'unknown')}`",
             f"- Distill run: `{plan.run_dir or plan.shards}`",
             f"- System prompt of the loop's calls: `{system.id if system else 'none (the chat template default)'}`",
             ""]
    prompts = run.prompts()
    if prompts:
        lines += ["| stage | template id |", "|---|---|", *(f"| {stage} | `{t.id}` |" for stage, t in prompts.items())]
    else:
        lines.append("The loop's prompts are unknown: the run folder has no readable `config.yaml`.")
    spec = plan.spec.metadata()
    pairs = ("method=dpo's pairs: improved rows whose p0 differs from the final plan" if cfg.format == "preference"
             else f"`data.keep={cfg.data.keep}`")
    lines += ["", "The exported prompt (the train job's): " + ", ".join(f"{k} `{v}`" for k, v in spec.items()) + ".",
              "", f"Rows: the train job's rule ({pairs}), `data.strategy={cfg.data.strategy}`, "
              f"`limit={cfg.limit}`; dev split `{cfg.data.dev_split}` of `data.dev_size={cfg.data.dev_size}` "
              f"(salt `{cfg.data.dev_salt}`, seed {cfg.seed}): a train job given the same `data.*` trains on "
              "`train` and measures dev loss on `dev`.", "", _yaml_block(plan.counts)]
    for stage, template in [*prompts.items(), *([("system", system)] if system else [])]:
        lines += ["", f"<details><summary>{stage}: <code>{template.id}</code></summary>", "", "```text",
                  template.text, "```", "</details>"]
    return lines


def _run_figures(plan: ExportPlan, run: RunProvenance) -> list[str]:
    """The run's figures: the shards' tally (the distill job's own, :class:`DistillStats`), else its summary."""
    lines = ["", "## The distill run", ""]
    s = plan.stats.as_dict() if plan.stats is not None else run.summary
    try:
        lines += [f"- Examples: {s['done']} ({s['ok']} ok, {s['errors']} errors)",
                  f"- Improved over p0: {s['improved']} ({s['improved_rate']:.1%} of the ok examples)",
                  f"- Calls per example: {s['calls_per_example']:.2f}",
                  f"- Tokens: {s['prompt_tokens']} prompt, {s['completion_tokens']} completion",
                  f"- Errors by reason: {s['error_reasons'] or 'none'}"]
    except (KeyError, TypeError, ValueError):
        lines.append("- Unknown: neither the shards nor a summary.json hold the run's figures.")
    if run.config_text:
        lines += ["", "Its resolved config (`config.yaml`):", "", _yaml_block(run.config_text)]
    return lines


def render_card(cfg: ExportConfig, plan: ExportPlan, run: RunProvenance, features: Features,
                totals: dict[str, dict[str, int]]) -> DatasetCard:
    origin = {"format": cfg.format, "prompt": plan.spec.metadata(), "model": plan.model, "source": plan.shards,
              "wandb_artifact": export_artifact_name(cfg.run_name)}
    data = card_data(features, totals, cfg.license, cfg.format, origin)
    title = f"SelfReVision {cfg.format} data distilled from {plan.model}"
    body = [f"# {title}", "", FORMAT_TEXT[cfg.format], "", "| split | examples |", "|---|---|",
            *[f"| {split} | {figures['examples']} |" for split, figures in totals.items()], "",
            "```python", "from datasets import load_dataset", "",
            f"data = load_dataset({(cfg.push_to_hub or 'FOLDER')!r})", "```", "",
            *_made_by(cfg, plan, run), *_run_figures(plan, run), "", "## Software", "",
            _yaml_block({**platform_version(), "export_config": cfg.model_dump(mode="json")})]
    return DatasetCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(body) + "\n")
