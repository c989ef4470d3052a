"""The one pairs ``input=`` reader: every input kind gives the same pairs, as a pandas frame
(evaluate) and as a Ray Dataset (distill), and every bad input is one ConfigError naming it."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from selfrevision.data.inputs import pairs_input, read_pairs, read_pairs_frame
from selfrevision.data.pairs import PAIR_COLUMNS
from selfrevision.errors import ConfigError

REQUESTS = ["Stack the red block on the blue one", "Wipe the table", "Put the cup in the sink"]


@pytest.fixture
def inputs(tmp_path) -> dict[str, str]:
    """The same three pairs as every input kind: an image folder, a CSV, parquet file/folder/glob."""
    folder = tmp_path / "images"
    folder.mkdir()
    names = [f"scene_{i}.png" for i in range(len(REQUESTS))]
    for i, name in enumerate(names):
        Image.new("RGB", (32, 24), (40 * i, 90, 200)).save(folder / name)
    pd.DataFrame({"image": names, "request": REQUESTS}).to_csv(folder / "requests.csv", index=False)
    csv = tmp_path / "pairs.csv"
    pd.DataFrame({"Image_Path": [f"images/{n}" for n in names], "User_Input": REQUESTS}).to_csv(csv, index=False)
    table = pa.table({"image_path": [str(folder / n) for n in names], "request": REQUESTS})
    pq.write_table(table, tmp_path / "pairs.parquet")
    shards = tmp_path / "shards"
    shards.mkdir()
    pq.write_table(table.slice(0, 2), shards / "part-0.parquet")
    pq.write_table(table.slice(2), shards / "part-1.parquet")
    return {
        "folder": str(folder),
        "csv": str(csv),
        "parquet file": str(tmp_path / "pairs.parquet"),
        "parquet folder": str(shards),
        "parquet glob": str(shards / "part-*.parquet"),
    }


KINDS = {"folder": "folder", "csv": "csv", "parquet file": "parquet", "parquet folder": "parquet",
         "parquet glob": "parquet"}


@pytest.mark.parametrize("name", list(KINDS))
def test_every_input_kind_gives_the_same_pairs(inputs, name):
    assert pairs_input(inputs[name]).kind == KINDS[name]
    frame = read_pairs_frame(inputs[name])
    assert sorted(frame["request"]) == sorted(REQUESTS)
    # CSV and folder paths resolve against the CSV's folder / the image folder: the same files
    assert sorted(Path(p).resolve() for p in frame["image_path"]) == sorted(
        (Path(inputs["folder"]) / f"scene_{i}.png").resolve() for i in range(len(REQUESTS)))
    if KINDS[name] != "parquet":
        assert list(frame.columns) == PAIR_COLUMNS and frame["pair_id"].nunique() == len(REQUESTS)


def test_a_glob_reads_exactly_its_matches(inputs):
    source = pairs_input(inputs["parquet glob"])
    assert [Path(p).name for p in source.paths] == ["part-0.parquet", "part-1.parquet"]
    one = read_pairs_frame(str(Path(inputs["parquet folder"]) / "part-1*.parquet"))
    assert list(one["request"]) == REQUESTS[2:]


@pytest.mark.parametrize("spec", [None, "", "demo"])
def test_no_input_is_the_demo_set(spec):
    source = pairs_input(spec)
    assert (source.kind, Path(source.spec).name) == ("parquet", "pairs.parquet")
    assert len(read_pairs_frame(spec)) == 2 * 14 + 6  # the demo's block goals twice + household scenes


def _bad_inputs(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "empty").mkdir()
    pq.write_table(pa.table({"prompt": ["x"], "image_path": ["a.png"]}), tmp_path / "no_request.parquet")
    pd.DataFrame({"path": ["a.png"], "text": ["x"]}).to_csv(tmp_path / "wrong.csv", index=False)
    (tmp_path / "notes.txt").write_text("not parquet\n")
    folder = tmp_path / "bad_requests"
    folder.mkdir()
    (folder / "requests.csv").write_text("file,goal\na.png,x\n")
    return {
        "missing csv": str(tmp_path / "nope.csv"),
        "missing path": str(tmp_path / "nope"),
        "empty glob": str(tmp_path / "*.nothing"),
        "folder without requests": str(tmp_path / "empty"),
        "requests without columns": str(folder),
        "csv without columns": str(tmp_path / "wrong.csv"),
        "parquet without request": str(tmp_path / "no_request.parquet"),
        "not parquet": str(tmp_path / "notes.txt"),
    }


BAD = {
    "missing csv": "input '{}' does not exist",
    "missing path": "input '{}' does not exist",
    "empty glob": "input '{}': the glob matches no file",
    "folder without requests": "input '{}': an image folder needs a requests.csv (columns image, request)",
    "requests without columns": "input '{}/requests.csv': needs the columns image and request",
    "csv without columns": "input '{}': a pairs CSV needs the columns Image_Path and User_Input (found: path, text)",
    "parquet without request": "input '{}': pairs parquet needs a request column and image_path or image_bytes "
                               "(found: prompt, image_path)",
    "not parquet": "input '{}': cannot read it as parquet",
}


@pytest.mark.parametrize("name", list(BAD))
def test_a_bad_input_is_one_sentence_naming_it(tmp_path, name):
    spec = _bad_inputs(tmp_path)[name]
    with pytest.raises(ConfigError) as error:
        read_pairs_frame(spec)
    assert str(error.value).startswith(BAD[name].format(spec))


@pytest.mark.timeout(120)
def test_the_ray_reader_detects_the_same_way(ray_local, inputs, tmp_path):
    for name in KINDS:
        rows = read_pairs(inputs[name]).take_all()
        assert sorted(r["request"] for r in rows) == sorted(REQUESTS), name
    assert len(read_pairs(inputs["parquet glob"], limit=2).take_all()) == 2
    (tmp_path / "bad").mkdir()
    bad = _bad_inputs(tmp_path / "bad")
    for name in ("missing csv", "empty glob", "folder without requests", "parquet without request"):
        with pytest.raises(ConfigError) as error:
            read_pairs(bad[name])
        assert str(error.value).startswith(BAD[name].format(bad[name])), name
