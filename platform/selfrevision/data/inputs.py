"""Read a job's pairs ``input=``: one detection of what the input is, for every job that reads pairs.

Accepted inputs (local paths or object-store URIs):

- nothing (or ``demo``): the built-in demo set;
- a CSV like the published ``vlm_dev_100.csv`` / ``block_eval.csv`` / ``hamster_eval.csv``
  (``Image_Path`` and ``User_Input`` columns; ``YOUR_PATH/`` is replaced by ``image_root``);
- an image folder holding a ``requests.csv`` (columns ``image`` and ``request``);
- parquet (a file, a folder of shards or a glob), such as the pairs the prepare job writes.

:func:`pairs_input` decides which, with the same checks and messages for every job; distill reads
the result as a Ray Dataset (:func:`read_pairs`, parquet read in parallel by Ray Data), evaluate,
which works in its driver, as a pandas frame (:func:`read_pairs_frame`). CSV and folder inputs
yield the columns of :data:`~selfrevision.data.pairs.PAIR_COLUMNS`; parquet keeps its own columns
(it must hold ``request`` and ``image_path`` or ``image_bytes``).
"""

from __future__ import annotations

import glob as globlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pandas as pd
import pyarrow.dataset as pads

from selfrevision.data.demo import demo_dataset_dir
from selfrevision.data.pairs import PAIR_COLUMNS, pair_id
from selfrevision.errors import ConfigError
from selfrevision.io.filesystems import read_bytes, resolve_filesystem

PLACEHOLDER = "YOUR_PATH/"
CSV_COLUMNS = {
    "Image_Path": "image_path",
    "User_Input": "request",
    "High_Level_Plan": "reference_plan",
    "Robot_Response": "robot_response",
    "items": "items",
    "Scene": "category",
}
DEMO_INPUTS = (None, "", "demo")


@dataclass(frozen=True)
class PairsInput:
    """What an ``input=`` is and where to read it."""

    spec: str  # as given (the demo set's parquet for no input), for messages
    kind: Literal["csv", "folder", "parquet"]
    # parquet: the path or URI, or a local glob's matches
    paths: str | list[str]


def pairs_input(spec: str | None) -> PairsInput:
    """Detect the kind of ``spec``; raises :class:`ConfigError` for an input that does not exist."""
    if spec in DEMO_INPUTS:
        spec = str(demo_dataset_dir() / "pairs.parquet")
    local = "://" not in spec
    if spec.endswith(".csv"):
        if local and not Path(spec).is_file():
            raise ConfigError(f"input {spec!r} does not exist")
        return PairsInput(spec, "csv", spec)
    if local and Path(spec).is_dir() and not list(Path(spec).glob("*.parquet")):
        return PairsInput(spec, "folder", spec)
    if local and any(ch in spec for ch in "*?["):
        paths = sorted(globlib.glob(spec))
        if not paths:
            raise ConfigError(f"input {spec!r}: the glob matches no file")
        return PairsInput(spec, "parquet", paths)
    if local and not Path(spec).exists():
        raise ConfigError(f"input {spec!r} does not exist")
    return PairsInput(spec, "parquet", spec)


def check_pairs_columns(spec: str, columns: list[str]) -> None:
    if "request" not in columns or not {"image_path", "image_bytes"} & set(columns):
        raise ConfigError(f"input {spec!r}: pairs parquet needs a request column and image_path or "
                          f"image_bytes (found: {', '.join(columns)})")


def read_pairs(spec: str | None, image_root: str | None = None, limit: int | None = None,
               num_cpus: float = 0.25):
    """The pairs of ``spec`` as a Ray Dataset (``num_cpus``: what each read task reserves)."""
    import ray.data

    source = pairs_input(spec)
    if source.kind == "parquet":
        ds = ray.data.read_parquet(source.paths, num_cpus=num_cpus)
        check_pairs_columns(source.spec, ds.columns())
    else:
        ds = ray.data.from_pandas(_read_table(source, image_root))
    return ds.limit(limit) if limit else ds


def read_pairs_frame(spec: str | None, image_root: str | None = None) -> pd.DataFrame:
    """The pairs of ``spec`` as a pandas frame, for a job that runs in its driver."""
    source = pairs_input(spec)
    if source.kind != "parquet":
        return _read_table(source, image_root)
    if isinstance(source.paths, list):
        filesystem, paths = None, source.paths
    else:
        filesystem, paths = resolve_filesystem(source.paths)
    try:
        frame = pads.dataset(paths, filesystem=filesystem, format="parquet").to_table().to_pandas()
    except (FileNotFoundError, OSError, ValueError) as exc:
        raise ConfigError(f"input {source.spec!r}: cannot read it as parquet ({exc})") from None
    check_pairs_columns(source.spec, list(frame.columns))
    return frame


def _read_table(source: PairsInput, image_root: str | None) -> pd.DataFrame:
    return read_pairs_csv(source.spec, image_root) if source.kind == "csv" else read_pairs_folder(source.spec)


def _join(root: str, rel: str) -> str:
    return f"{root.rstrip('/')}/{rel.lstrip('/')}" if "://" in root else str(Path(root) / rel)


def _normalise(frame: pd.DataFrame, source: str) -> pd.DataFrame:
    for column in PAIR_COLUMNS:
        if column not in frame:
            frame[column] = None
    frame["source"] = frame["source"].fillna(source)
    frame["request"] = frame["request"].fillna("").astype(str)
    frame["image_path"] = frame["image_path"].astype(object)
    missing_ids = frame["pair_id"].isna()
    frame.loc[missing_ids, "pair_id"] = [
        pair_id(str(p), r) for p, r in zip(frame.loc[missing_ids, "image_path"], frame.loc[missing_ids, "request"])
    ]
    return frame[PAIR_COLUMNS].astype(object).where(frame[PAIR_COLUMNS].notna(), None)


def read_pairs_csv(uri: str, image_root: str | None) -> pd.DataFrame:
    frame = pd.read_csv(io.StringIO(read_bytes(uri).decode()))
    if "Image_Path" not in frame or "User_Input" not in frame:
        raise ConfigError(f"input {uri!r}: a pairs CSV needs the columns Image_Path and User_Input "
                          f"(found: {', '.join(map(str, frame.columns))})")
    frame = frame[[c for c in CSV_COLUMNS if c in frame]].rename(columns=CSV_COLUMNS)
    paths = frame["image_path"].astype(str)
    if paths.str.startswith(PLACEHOLDER).any():
        if not image_root:
            raise ConfigError(f"input {uri!r} has {PLACEHOLDER} placeholders in Image_Path; set image_root=DIR")
        paths = paths.map(lambda p: _join(image_root, p.removeprefix(PLACEHOLDER)))
    elif image_root:
        paths = paths.map(lambda p: p if p.startswith("/") or "://" in p else _join(image_root, p))
    else:
        base = str(Path(uri).parent) if "://" not in uri else uri.rsplit("/", 1)[0]
        paths = paths.map(lambda p: p if p.startswith("/") or "://" in p else _join(base, p))
    frame["image_path"] = paths
    return _normalise(frame, source=Path(uri).stem)


def read_pairs_folder(folder: str) -> pd.DataFrame:
    requests = Path(folder) / "requests.csv"
    if not requests.is_file():
        raise ConfigError(f"input {folder!r}: an image folder needs a requests.csv (columns image, request)")
    frame = pd.read_csv(requests)
    if not {"image", "request"} <= set(frame.columns):
        raise ConfigError(f"input {str(requests)!r}: needs the columns image and request")
    frame = frame.rename(columns={"image": "image_path"})
    frame["image_path"] = frame["image_path"].map(lambda p: str(Path(folder) / p))
    return _normalise(frame, source=Path(folder).name)
