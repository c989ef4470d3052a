"""Atomic shards, exactly-once bookkeeping, safe image decoding and the pairs readers."""

import io

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from selfrevision.data.images import ImageError, decode_image, fit_to_budget, load_image
from selfrevision.data.inputs import read_pairs_csv, read_pairs_folder
from selfrevision.errors import ConfigError
from selfrevision.io import ShardWriter, deduplicate_shards, list_shards, read_shards, scan_done_ids


def rows(ids):
    return [{"example_id": i, "value": len(i)} for i in ids]


def test_shards_are_content_named_and_idempotent(tmp_path):
    writer = ShardWriter(str(tmp_path / "out"))
    first = writer.write(rows(["a", "b"]))
    again = writer.write(rows(["b", "a"]))  # a retried task writing the same batch
    assert first == again
    assert len(list_shards(str(tmp_path / "out"))) == 1
    writer.write(rows(["c"]))
    assert scan_done_ids(str(tmp_path / "out")) == {"a", "b", "c"}
    assert writer.write([]) is None


def test_temporary_files_are_never_read_as_shards(tmp_path):
    out = tmp_path / "out"
    ShardWriter(str(out)).write(rows(["a"]))
    (out / ".part-zzz.parquet.123.tmp").write_bytes(b"half a file")
    assert scan_done_ids(str(out)) == {"a"}


def test_deduplicate_keeps_each_id_once(tmp_path):
    out = str(tmp_path / "out")
    writer = ShardWriter(out)
    writer.write(rows(["a", "b"]))
    writer.write(rows(["b", "c"]))  # different batch boundary, overlapping id
    assert read_shards(out).num_rows == 4
    assert deduplicate_shards(out) == 1
    table = read_shards(out)
    assert sorted(table.column("example_id").to_pylist()) == ["a", "b", "c"]


def png_bytes(image, **kw):
    buffer = io.BytesIO()
    image.save(buffer, format=kw.pop("format", "PNG"), **kw)
    return buffer.getvalue()


@pytest.mark.parametrize("mode", ["L", "RGBA", "CMYK", "P", "I;16", "LA", "1"])
def test_every_mode_becomes_rgb(mode):
    base = Image.new("RGB", (40, 30), (10, 200, 30))
    if mode == "I;16":
        image = Image.fromarray((np.arange(1200, dtype=np.uint16).reshape(30, 40) * 50))
        data = png_bytes(image)
    elif mode == "CMYK":
        data = png_bytes(base.convert("CMYK"), format="JPEG")
    else:
        data = png_bytes(base.convert(mode))
    out = decode_image(data)
    assert out.mode == "RGB" and out.size == (40, 30)


def test_rgba_transparent_pixels_become_white():
    image = Image.new("RGBA", (4, 4), (255, 0, 0, 0))
    out = decode_image(png_bytes(image))
    assert out.getpixel((0, 0)) == (255, 255, 255)


def test_exif_orientation_is_applied():
    image = Image.new("RGB", (60, 20), "blue")
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees on display
    data = png_bytes(image, format="JPEG", exif=exif.tobytes())
    assert decode_image(data).size == (20, 60)


def test_corrupt_empty_missing_and_bombs(tmp_path):
    with pytest.raises(ImageError) as err:
        decode_image(b"")
    assert err.value.reason == "empty_file"
    truncated = png_bytes(Image.new("RGB", (300, 300), "red"), format="JPEG")[:200]
    with pytest.raises(ImageError) as err:
        decode_image(truncated)
    assert err.value.reason == "corrupt"
    with pytest.raises(ImageError) as err:
        load_image(tmp_path / "nope.png")
    assert err.value.reason == "missing"
    with pytest.raises(ImageError) as err:
        decode_image(png_bytes(Image.new("L", (3000, 3000))), max_decode_pixels=1_000_000)
    assert err.value.reason == "too_large"


def test_huge_image_fits_pixel_budget():
    image = Image.new("RGB", (6000, 6000), "gray")
    out = decode_image(png_bytes(image), max_pixels=448 * 448)
    assert out.size[0] * out.size[1] <= 448 * 448 and out.size[0] == out.size[1]
    assert fit_to_budget(Image.new("RGB", (10, 10)), 10_000).size == (10, 10)  # never upscales


def test_reference_csv_placeholder_needs_image_root(tmp_path):
    csv = tmp_path / "dev.csv"
    csv.write_text("Image_Path,User_Input,High_Level_Plan\nYOUR_PATH/a/b.jpg,Tidy up,1. Go |2. Tidy\n")
    with pytest.raises(ConfigError, match="image_root"):
        read_pairs_csv(str(csv), None)
    frame = read_pairs_csv(str(csv), "/data")
    assert frame.loc[0, "image_path"] == "/data/a/b.jpg"
    assert frame.loc[0, "request"] == "Tidy up" and frame.loc[0, "reference_plan"] == "1. Go |2. Tidy"
    assert isinstance(frame.loc[0, "pair_id"], str)


def test_shipped_reference_csvs_parse(reference_data):
    from pathlib import Path

    dev = read_pairs_csv(str(reference_data / "vlm_dev_100.csv"), str(reference_data))
    block = read_pairs_csv(str(reference_data / "block_eval.csv"), str(reference_data))
    assert len(dev) == 100 and len(block) == 70
    assert Path(block.loc[0, "image_path"]).is_file()


def test_image_folder_with_requests(tmp_path):
    Image.new("RGB", (8, 8)).save(tmp_path / "x.png")
    with pytest.raises(ConfigError, match="requests.csv"):
        read_pairs_folder(str(tmp_path))
    (tmp_path / "requests.csv").write_text("image,request\nx.png,Move the cup\nx.png,Wipe the table\n")
    frame = read_pairs_folder(str(tmp_path))
    assert list(frame["request"]) == ["Move the cup", "Wipe the table"]
    assert frame["pair_id"].nunique() == 2


def test_demo_dataset_is_deterministic_and_complete(tmp_path, monkeypatch):
    from selfrevision.data import demo

    monkeypatch.setenv("SELFREVISION_CACHE", str(tmp_path / "a"))
    first = pq.read_table(demo.demo_dataset_dir() / "pairs.parquet")
    monkeypatch.setenv("SELFREVISION_CACHE", str(tmp_path / "b"))
    second_dir = demo.demo_dataset_dir()
    second = pq.read_table(second_dir / "pairs.parquet")
    assert first.column("pair_id").to_pylist() == second.column("pair_id").to_pylist()
    requests = set(first.column("request").to_pylist())
    assert set(demo.BLOCK_GOALS) <= requests and len(first) == 2 * 14 + 6
    a = (tmp_path / "a" / demo.DEMO_VERSION / "images" / "blocks_6_0.png").read_bytes()
    b = (second_dir / "images" / "blocks_6_0.png").read_bytes()
    assert a == b
