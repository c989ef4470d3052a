"""Listing and selection of the prepare job: every layout, paths only, deterministic samples."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from selfrevision.config import load_config
from selfrevision.errors import ConfigError
from selfrevision.paths import REPO_ROOT
from selfrevision.prepare.config import PrepareConfig, SelectConfig
from selfrevision.prepare.select import load_paper_categories, select_images, wanted_categories
from selfrevision.prepare.sources import image_id, list_candidates, open_input
from tests.fixtures.prepare_data import encode, places365_tree, scene

CONF = REPO_ROOT / "conf"
JPEG = encode(scene(160, 140))


def config(*overrides: str) -> PrepareConfig:
    return load_config(PrepareConfig, CONF / "prepare.yaml", list(overrides))


def listed(cfg: PrepareConfig, wanted=None):
    tree, fmt = open_input(cfg)
    return list_candidates(cfg, tree, fmt, wanted)


def test_paper_categories_are_the_papers_55_in_its_order():
    categories = load_paper_categories(CONF / "places365_categories.yaml")
    names = [c.paper for c in categories]
    assert len(names) == 55 == len(set(names))
    assert names[:4] == [
        "airplane cabin",
        "airport terminal",
        "apartment building outdoor",
        "aquatic theater",
    ]
    assert names[-3:] == ["restaurant kitchen", "storage room", "utility room"]
    folders = {c.paper: c.places365 for c in categories}
    assert folders["bazaar indoor"] == "bazaar/indoor"
    assert folders["florist shop indoor"] == "florist_shop/indoor"
    assert folders["pub indoor"] == "pub/indoor"
    assert folders["kindergarten classroom"] == "kindergarden_classroom"  # Places365's spelling
    unmapped = sorted(c.paper for c in categories if c.places365 is None)
    assert unmapped == [
        "aquatic theater",
        "dinette home",
        "florist shop outdoor",
        "gallery",
        "game room",
        "kitchenette",
    ]


def test_places365_train_tree_lists_only_the_wanted_category_folders(tmp_path):
    root = places365_tree(
        tmp_path / "places",
        {
            "kitchen": {"00000001.jpg": JPEG, "00000002.jpg": JPEG, ".hidden.jpg": JPEG, "notes.txt": b"x"},
            "bazaar/indoor": {"00000001.jpg": JPEG},
            "airfield": {"00000001.jpg": JPEG},
        },
    )
    cfg = config(f"input={root}")
    _, fmt = open_input(cfg)
    assert fmt == "places365"
    wanted, unmapped = wanted_categories(cfg.select, fmt, CONF)
    assert "kitchen" in wanted and "airfield" not in wanted and len(wanted) == 49 and len(unmapped) == 6
    listing = listed(cfg, wanted)
    rows = listing.table.to_pylist()
    assert sorted((r["category"], Path(r["image_path"]).name) for r in rows) == [
        ("bazaar/indoor", "00000001.jpg"),
        ("kitchen", "00000001.jpg"),
        ("kitchen", "00000002.jpg"),
    ]
    assert all(r["source"] == "places365-train" and Path(r["image_path"]).is_file() for r in rows)
    assert rows[0]["image_id"] == image_id(str(Path(rows[0]["image_path"]).relative_to(root)))
    assert "barn" in listing.missing_categories and "kitchen" not in listing.missing_categories


def test_places365_official_file_list_and_val_split(tmp_path):
    root = places365_tree(
        tmp_path / "places",
        {"kitchen": {"00000001.jpg": JPEG}, "pub/indoor": {"00000007.jpg": JPEG}},
        val={
            "Places365_val_00000001.jpg": ("kitchen", JPEG),
            "Places365_val_00000002.jpg": ("airfield", JPEG),
            "Places365_val_00000003.jpg": ("pub/indoor", JPEG),
        },
    )
    from_list = listed(
        config(f"input={root}", "source.places365.file_list=places365_train_standard.txt"),
        ["kitchen", "pub/indoor"],
    )
    from_tree = listed(config(f"input={root}"), ["kitchen", "pub/indoor"])
    assert sorted(from_list.table.column("image_id").to_pylist()) == sorted(
        from_tree.table.column("image_id").to_pylist()
    )
    val = listed(config(f"input={root}", "source.places365.split=val"), ["kitchen", "pub/indoor"])
    assert sorted((r["category"], Path(r["image_path"]).name) for r in val.table.to_pylist()) == [
        ("kitchen", "Places365_val_00000001.jpg"),
        ("pub/indoor", "Places365_val_00000003.jpg"),
    ]
    assert set(val.table.column("source").to_pylist()) == {"places365-val"}


def test_ids_survive_moving_the_dataset_and_uri_inputs_work(tmp_path):
    images = {"kitchen": {"00000001.jpg": JPEG, "00000002.jpg": JPEG}}
    here = listed(config(f"input={places365_tree(tmp_path / 'a', images)}"), ["kitchen"]).table
    there = listed(config(f"input=file://{places365_tree(tmp_path / 'b', images)}"), ["kitchen"]).table
    assert here.column("image_id").to_pylist() == there.column("image_id").to_pylist()
    assert all(p.startswith("file://") for p in there.column("image_path").to_pylist())


def test_folder_paths_and_parquet_inputs(tmp_path):
    folder = tmp_path / "photos"
    (folder / "kitchen").mkdir(parents=True)
    (folder / "kitchen" / "a.JPG").write_bytes(JPEG)
    (folder / "top.png").write_bytes(JPEG)
    (folder / "readme.md").write_text("not an image")
    rows = listed(config(f"input={folder}")).table.to_pylist()
    assert sorted((r["category"] or "", Path(r["image_path"]).name) for r in rows) == [
        ("", "top.png"),
        ("kitchen", "a.JPG"),
    ]

    paths = tmp_path / "list.txt"
    paths.write_text(f"# a comment\nkitchen/a.JPG\tkitchen\n{folder / 'top.png'}\n\n")
    rows = listed(config(f"input={paths}", f"image_root={folder}")).table.to_pylist()
    assert [(r["category"], r["image_path"]) for r in rows] == [
        ("kitchen", str(folder / "kitchen" / "a.JPG")),
        (None, str(folder / "top.png")),
    ]

    pq.write_table(
        pa.table({"image_path": ["kitchen/a.JPG", "top.png"], "category": ["kitchen", "den"]}),
        tmp_path / "paths.parquet",
    )
    listing = listed(config(f"input={tmp_path / 'paths.parquet'}", f"image_root={folder}"), ["den"])
    assert listing.bytes_column is None
    assert listing.table.to_pylist()[0]["image_path"] == str(folder / "top.png")

    struct = pa.StructArray.from_arrays(
        [pa.array([JPEG, JPEG], pa.binary()), pa.array(["x.jpg", "y.jpg"])], names=["bytes", "path"]
    )
    pq.write_table(pa.table({"image_bytes": struct, "category": ["a", "b"]}), tmp_path / "hf.parquet")
    listing = listed(config(f"input={tmp_path / 'hf.parquet'}"))
    assert listing.bytes_column == "image_bytes" and listing.table.column("image_id").to_pylist() == [
        image_id("x.jpg"),
        image_id("y.jpg"),
    ]

    pq.write_table(pa.table({"image_bytes": [JPEG]}), tmp_path / "anonymous.parquet")
    with pytest.raises(ConfigError, match="id"):
        listed(config(f"input={tmp_path / 'anonymous.parquet'}"))


def test_bad_inputs_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="input= is required"):
        listed(config())
    with pytest.raises(ConfigError, match="does not exist"):
        listed(config(f"input={tmp_path / 'nowhere'}"))
    (tmp_path / "data.bin").write_bytes(b"x")
    with pytest.raises(ConfigError, match="parquet file or a path list"):
        listed(config(f"input={tmp_path / 'data.bin'}"))


def candidates(n_per_category: dict[str, int]) -> pa.Table:
    rows = [(f"{c}/{i:05d}.jpg", c) for c, n in n_per_category.items() for i in range(n)]
    return pa.table(
        {
            "image_id": [image_id(p) for p, _ in rows],
            "image_path": [p for p, _ in rows],
            "category": [c for _, c in rows],
            "source": ["test"] * len(rows),
        }
    )


def test_selection_is_deterministic_per_category_and_order_independent():
    table = candidates({"kitchen": 40, "barn": 25, "pub/indoor": 3})
    select = SelectConfig(per_category=10)
    first = select_images(table, select, seed=0, limit=None)
    assert (
        first.column("image_id").to_pylist()
        == select_images(table, select, 0, None).column("image_id").to_pylist()
    )
    shuffled = table.take(pa.array(list(reversed(range(table.num_rows)))))
    assert (
        first.column("image_id").to_pylist()
        == select_images(shuffled, select, 0, None).column("image_id").to_pylist()
    )
    counts = {c: first.column("category").to_pylist().count(c) for c in ("kitchen", "barn", "pub/indoor")}
    assert counts == {"kitchen": 10, "barn": 10, "pub/indoor": 3}
    other = select_images(table, select, seed=1, limit=None)
    assert set(other.column("image_id").to_pylist()) != set(first.column("image_id").to_pylist())
    # More images in one category leave the others' samples alone.
    grown = select_images(candidates({"kitchen": 80, "barn": 25, "pub/indoor": 3}), select, 0, None)
    barn = [
        i
        for i, c in zip(first.column("image_id").to_pylist(), first.column("category").to_pylist())
        if c == "barn"
    ]
    assert barn == [
        i
        for i, c in zip(grown.column("image_id").to_pylist(), grown.column("category").to_pylist())
        if c == "barn"
    ]
    # limit= takes the first images of the rank order: a prefix, spread over the categories.
    limited = select_images(table, select, 0, limit=6).column("image_id").to_pylist()
    assert limited == first.column("image_id").to_pylist()[:6]


def test_other_fsspec_file_systems_list_and_read(tmp_path):
    import fsspec

    from selfrevision.data.images import ImageError
    from selfrevision.data.images import read_image_bytes as read_bytes

    memory = fsspec.filesystem("memory")
    memory.pipe("/bucket-prepare/photos/kitchen/a.jpg", JPEG)
    memory.pipe("/bucket-prepare/photos/kitchen/empty.jpg", b"")
    try:
        rows = listed(config("input=memory://bucket-prepare/photos")).table.to_pylist()
        assert [(r["category"], r["image_path"]) for r in rows] == [
            ("kitchen", "memory://bucket-prepare/photos/kitchen/a.jpg"),
            ("kitchen", "memory://bucket-prepare/photos/kitchen/empty.jpg"),
        ]
        assert read_bytes(rows[0]["image_path"]) == JPEG
        with pytest.raises(ImageError, match="empty_file"):
            read_bytes(rows[1]["image_path"])
        with pytest.raises(ImageError, match="missing"):
            read_bytes("memory://bucket-prepare/photos/nothing.jpg")
    finally:
        memory.rm("/bucket-prepare", recursive=True)
