"""An exported data set (the folder ``jobs/export.py`` writes) as the train job's input.

A folder whose dataset card (``README.md``) carries the :data:`CARD_KEY` metadata the export writes
is read with ``datasets.load_dataset``: ``sft`` records train ``method=sft``, ``preference`` records
``method=dpo``. The rows, the splits and the prompt text are the export's own (it applied the train
job's data rules when it was made), so ``data.keep`` and ``data.dev_*`` do not select again
(and ``limit``, which would, is refused); the prompt metadata saved with each checkpoint is the one
the export recorded, so the evaluate job asks a checkpoint in the words its data was written in.
A record becomes the flat example the distill path builds
(:func:`selfrevision.train.data.to_example`): the system and user texts, the completion,
``rejected`` for a pair, the image's bytes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from huggingface_hub.constants import REPOCARD_NAME

from selfrevision.errors import ConfigError

CARD_KEY = "selfrevision"  # the dataset card's metadata section the export writes
FORMAT_OF_METHOD = {"sft": "sft", "dpo": "preference"}


def export_origin(uri: str | None) -> dict[str, Any] | None:
    """The card's :data:`CARD_KEY` section when ``uri`` is a local export folder, else None."""
    from huggingface_hub import DatasetCard

    card = Path(uri) / REPOCARD_NAME if uri and "://" not in uri else None
    if card is None or not card.is_file():
        return None
    return DatasetCard.load(card).data.to_dict().get(CARD_KEY)


def _text(message: dict[str, Any]) -> str:
    return "".join(part["text"] for part in message["content"] if part["type"] == "text")


def record_example(record: dict[str, Any], fmt: str) -> dict[str, Any]:
    """One exported record as a flat training example."""
    turns, completion = ((record["prompt"], record["chosen"][-1]) if fmt == "preference"
                         else (record["messages"][:-1], record["messages"][-1]))
    example = {"example_id": record["example_id"], "image_path": None, "image_bytes": record["images"][0]["bytes"],
               "system": next((_text(m) for m in turns if m["role"] == "system"), ""),
               "user": next(_text(m) for m in turns if m["role"] == "user"), "completion": _text(completion)}
    if fmt == "preference":
        example["rejected"] = _text(record["rejected"][-1])
    return example


def read_export(folder: str, origin: dict[str, Any], method: str, dev_size: int,
                limit: int | None) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The export's train and dev examples, checked against ``method``, ``data.dev_size`` and ``limit``."""
    import datasets

    fmt, wanted = origin.get("format"), FORMAT_OF_METHOD[method]
    if fmt != wanted:
        raise ConfigError(f"input {folder!r}: a {fmt} export; method={method} trains on a {wanted} export "
                          f"(jobs/export.py format={wanted})")
    if limit is not None:
        raise ConfigError(f"limit={limit}: input {folder!r} is an export, trained on as exported; give limit= "
                          "to the export job instead")
    loaded = datasets.load_dataset(folder)
    if "train" not in loaded:
        raise ConfigError(f"input {folder!r}: the export has no train split")
    if dev_size and "dev" not in loaded:
        raise ConfigError(f"input {folder!r}: the export has no dev split; set data.dev_size=0 to train without one")
    undecoded = datasets.List(datasets.Image(decode=False))
    train, dev = ([record_example(r, fmt) for r in loaded[name].cast_column("images", undecoded)]
                  if name in loaded else [] for name in ("train", "dev"))
    return train, dev
