"""List the candidate images of ``input=`` — paths and categories only, never image bytes.

Listing is the cheap half of reading: it yields one row per image (a stable ``image_id``, the
path, the category) so the selection can run before a single image is opened. Layouts:

- ``places365``: a Places365 download (recognised by ``categories_places365.txt`` in the root).
  ``train`` lists the selected category folders of the train tree (``<images_dir>/<letter>/<category>/``;
  the standard and the challenge sets share this layout) or reads an official train list;
  ``val`` reads ``places365_val.txt`` (file name, category index) against the category list.
- ``folder``: every image file under a folder, recursively; the category is the folder the file
  sits in, relative to the root (none for files at the top).
- ``paths``: a text file with one path or URI per line, optionally followed by a tab and a
  category; relative paths are resolved against ``image_root`` (else the list's folder).
- ``parquet``: a file or a folder of parquet files, with an image-bytes column (or the Hugging
  Face ``{bytes, path}`` image struct) or a path column. Listing reads only the id, path and
  category columns; the bytes are read by the pipeline for the selected rows.

Every location may be a local path or an object-store URI (``s3://``, ``gs://``, ``hdfs://``
through pyarrow's file systems; any other fsspec protocol through fsspec). The ``image_id`` is a
hash of the image's path *relative to the input root* (or of the parquet id column), so the same
dataset copied to another disk or bucket keeps its ids — and resumes.
"""

from __future__ import annotations

import hashlib
import posixpath
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.fs as pafs

from selfrevision.errors import ConfigError
from selfrevision.io.filesystems import resolve_filesystem
from selfrevision.prepare.config import Places365Source, PrepareConfig, SourceConfig

CANDIDATE_SCHEMA = pa.schema(
    [
        ("image_id", pa.string()),
        ("image_path", pa.string()),
        ("category", pa.string()),
        ("source", pa.string()),
    ]
)
PLACES365_TRAIN_DIRS = ("data_large_standard", "data_large", "data_256_standard", "data_256")
PLACES365_VAL_DIRS = ("val_large", "val_256")
PATH_LIST_SUFFIXES = (".txt", ".lst")


@dataclass
class Listing:
    """The candidates of an input and what the pipeline needs to read them."""

    table: pa.Table  # CANDIDATE_SCHEMA
    # Parquet inputs whose bytes live in the files: the files and the column holding the image.
    parquet_files: list[str] = field(default_factory=list)
    parquet_columns: list[str] = field(default_factory=list)
    bytes_column: str | None = None
    # Requested categories with no images in the input (Places365 folders that do not exist).
    missing_categories: list[str] = field(default_factory=list)


def image_id(key: str) -> str:
    """The stable id of an image: a hash of its path relative to the input root (or its parquet id)."""
    return hashlib.blake2b(key.encode(), digest_size=10).hexdigest()


class InputTree:
    """One input root: joins relative paths into the URIs the pipeline reads, and lists files."""

    def __init__(self, uri: str) -> None:
        self.uri = uri.rstrip("/") if "://" in uri else str(Path(uri).expanduser().resolve())
        self.fs, self.root = resolve_filesystem(self.uri)

    def info(self, rel: str = "") -> pafs.FileInfo:
        return self.fs.get_file_info(self.fs_path(rel))

    def exists(self, rel: str = "") -> bool:
        return self.info(rel).type != pafs.FileType.NotFound

    def is_dir(self, rel: str = "") -> bool:
        return self.info(rel).type == pafs.FileType.Directory

    def fs_path(self, rel: str) -> str:
        return posixpath.join(self.root, rel) if rel else self.root

    def uri_of(self, rel: str) -> str:
        """What the pipeline will read: a local path, or a URI on the input's file system."""
        return posixpath.join(self.uri, rel) if rel else self.uri

    def read_text(self, rel: str = "") -> str:
        with self.fs.open_input_stream(self.fs_path(rel)) as handle:
            return handle.read().decode()

    def files(self, rel: str = "", extensions: list[str] | None = None, recursive: bool = True) -> list[str]:
        """Files under ``rel``, relative to the root, sorted; hidden files skipped."""
        selector = pafs.FileSelector(self.fs_path(rel), recursive=recursive, allow_not_found=True)
        suffixes = tuple(e.lower() for e in extensions) if extensions else None
        found = []
        for entry in self.fs.get_file_info(selector):
            if entry.type != pafs.FileType.File:
                continue
            relative = posixpath.relpath(entry.path, self.root)
            if any(part.startswith(".") for part in relative.split("/")):
                continue
            if suffixes is None or relative.lower().endswith(suffixes):
                found.append(relative)
        return sorted(found)


def _table(rows: list[tuple[str, str, str | None]], source: str) -> pa.Table:
    """Candidate rows from ``(id key, image path or URI, category)`` triples."""
    return pa.table(
        {
            "image_id": [image_id(key) for key, _, _ in rows],
            "image_path": [path for _, path, _ in rows],
            "category": [category for _, _, category in rows],
            "source": [source] * len(rows),
        },
        schema=CANDIDATE_SCHEMA,
    )


def detect_format(tree: InputTree, source: SourceConfig) -> str:
    if source.format != "auto":
        return source.format
    if tree.info().type == pafs.FileType.File:
        if tree.uri.endswith(".parquet"):
            return "parquet"
        if tree.uri.endswith(PATH_LIST_SUFFIXES):
            return "paths"
        raise ConfigError(
            f"input {tree.uri!r}: a file input must be a parquet file or a path list "
            f"({', '.join(PATH_LIST_SUFFIXES)})"
        )
    if tree.exists(source.places365.categories_file):
        return "places365"
    if tree.files(extensions=[".parquet"], recursive=False):
        return "parquet"
    return "folder"


def places365_categories(tree: InputTree, categories_file: str) -> dict[int, str]:
    """Category names by label index, from ``categories_places365.txt`` (``/b/bazaar/indoor 46``)."""
    if not tree.exists(categories_file):
        raise ConfigError(f"input {tree.uri!r}: no {categories_file} (the Places365 category list)")
    by_index: dict[int, str] = {}
    for line in tree.read_text(categories_file).splitlines():
        if line.strip():
            name, index = line.rsplit(maxsplit=1)
            by_index[int(index)] = _strip_letter(name)
    return by_index


def _strip_letter(name: str) -> str:
    """``/b/bazaar/indoor`` -> ``bazaar/indoor`` (the category list's and train lists' letter level)."""
    parts = [p for p in name.strip().split("/") if p]
    return "/".join(parts[1:]) if len(parts) > 1 and len(parts[0]) == 1 else "/".join(parts)


def _places365_images_dir(tree: InputTree, settings: Places365Source, split: str) -> str:
    if settings.images_dir:
        if not tree.is_dir(settings.images_dir):
            raise ConfigError(
                f"input {tree.uri!r}: source.places365.images_dir {settings.images_dir!r} is not a folder"
            )
        return settings.images_dir
    candidates = PLACES365_TRAIN_DIRS if split == "train" else PLACES365_VAL_DIRS
    for name in candidates:
        if tree.is_dir(name):
            return name
    raise ConfigError(
        f"input {tree.uri!r}: no Places365 {split} images folder (looked for "
        f"{', '.join(candidates)}); set source.places365.images_dir"
    )


def list_places365(
    tree: InputTree, cfg: SourceConfig, wanted: list[str] | None, extensions: list[str]
) -> Listing:
    settings = cfg.places365
    known = places365_categories(tree, settings.categories_file)
    wanted = [known[i] for i in sorted(known)] if wanted is None else wanted
    images_dir = _places365_images_dir(tree, settings, settings.split)
    source = f"places365-{settings.split}"
    rows: list[tuple[str, str, str | None]] = []
    if settings.split == "val":
        if not tree.exists(settings.val_list):
            raise ConfigError(f"input {tree.uri!r}: no {settings.val_list} (the Places365 validation list)")
        keep = set(wanted)
        for line in tree.read_text(settings.val_list).splitlines():
            if not line.strip():
                continue
            name, index = line.split()
            category = known.get(int(index))
            if category in keep:
                rel = posixpath.join(images_dir, name)
                rows.append((rel, tree.uri_of(rel), category))
    elif settings.file_list:
        if not tree.exists(settings.file_list):
            raise ConfigError(f"input {tree.uri!r}: no {settings.file_list}")
        keep = set(wanted)
        for line in tree.read_text(settings.file_list).splitlines():
            if not line.strip():
                continue
            name = line.split()[0].lstrip("/")
            category = _strip_letter(posixpath.dirname(name))
            if category in keep:
                rel = posixpath.join(images_dir, name)
                rows.append((rel, tree.uri_of(rel), category))
    else:
        for category in wanted:
            # data_large/b/bazaar/indoor/ (the archives' layout), or data_large/bazaar/indoor/.
            for folder in (
                posixpath.join(images_dir, category[0], category),
                posixpath.join(images_dir, category),
            ):
                if tree.is_dir(folder):
                    rows.extend((rel, tree.uri_of(rel), category) for rel in tree.files(folder, extensions))
                    break
    found = {category for _, _, category in rows}
    return Listing(_table(rows, source), missing_categories=[c for c in wanted if c not in found])


def list_folder(tree: InputTree, extensions: list[str]) -> Listing:
    rows = []
    for rel in tree.files(extensions=extensions):
        parent = posixpath.dirname(rel)
        rows.append((rel, tree.uri_of(rel), parent or None))
    return Listing(_table(rows, "folder"))


def list_paths(tree: InputTree, image_root: str | None) -> Listing:
    base = InputTree(image_root) if image_root else InputTree(posixpath.dirname(tree.uri) or ".")
    rows = []
    for line in tree.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        path, _, category = line.strip().partition("\t")
        absolute = path.startswith("/") or "://" in path
        rows.append((path, path if absolute else base.uri_of(path), category.strip() or None))
    return Listing(_table(rows, "paths"))


def parquet_image(row: dict, source: SourceConfig) -> tuple[str | None, str | None, bytes | None]:
    """``(id key, path, bytes)`` of a parquet row, whichever of the id, path and image columns it has.

    The id key is the id column if there is one, else the path as stored (before ``image_root``
    is joined, so the id survives moving the images).
    """
    image = row.get(source.image_column)
    path = row.get(source.path_column)
    data = image
    if isinstance(image, dict):  # the Hugging Face image struct
        path = path or image.get("path")
        data = image.get("bytes")
    key = row.get(source.id_column)
    return (str(key) if key is not None else path), path, data


def list_parquet(tree: InputTree, cfg: SourceConfig, image_root: str | None) -> Listing:
    parts = [""] if tree.info().type == pafs.FileType.File else tree.files(extensions=[".parquet"])
    if not parts:
        raise ConfigError(f"input {tree.uri!r}: no parquet files")
    dataset = pads.dataset([tree.fs_path(p) for p in parts], filesystem=tree.fs, format="parquet")
    names = dataset.schema.names
    image_type = dataset.schema.field(cfg.image_column).type if cfg.image_column in names else None
    # Read everything but the image bytes: a struct image column contributes only its path.
    projection = {
        c: pads.field(c) for c in (cfg.id_column, cfg.path_column, cfg.category_column) if c in names
    }
    if image_type is not None and pa.types.is_struct(image_type) and image_type.get_field_index("path") >= 0:
        projection[cfg.image_column] = pc.make_struct(
            pads.field(cfg.image_column, "path"), field_names=["path"]
        )
    if image_type is None and cfg.path_column not in names:
        raise ConfigError(
            f"input {tree.uri!r}: parquet needs an image column {cfg.image_column!r} or a path "
            f"column {cfg.path_column!r} (found: {', '.join(names)})"
        )
    base = InputTree(image_root) if image_root else None
    rows = []
    for row in dataset.to_table(columns=projection).to_pylist():
        key, path, _ = parquet_image(row, cfg)
        if key is None:
            raise ConfigError(
                f"input {tree.uri!r}: a row has no {cfg.id_column!r} and no path; parquet with "
                "image bytes needs an id or a path column to identify images"
            )
        if path and base is not None and not (path.startswith("/") or "://" in path):
            path = base.uri_of(path)
        category = row.get(cfg.category_column)
        rows.append((key, path, None if category is None else str(category)))
    if image_type is None:
        return Listing(_table(rows, "parquet"))
    return Listing(
        _table(rows, "parquet"),
        parquet_files=[tree.uri_of(p) for p in parts],
        parquet_columns=names,
        bytes_column=cfg.image_column,
    )


def open_input(cfg: PrepareConfig) -> tuple[InputTree, str]:
    """The input's tree and its format (``source.format``, or recognised from the layout)."""
    if not cfg.input:
        raise ConfigError("input= is required: a Places365 root, an image folder, a path list or parquet")
    tree = InputTree(cfg.input)
    if not tree.exists():
        raise ConfigError(f"input {tree.uri!r} does not exist")
    return tree, detect_format(tree, cfg.source)


def list_candidates(cfg: PrepareConfig, tree: InputTree, fmt: str, wanted: list[str] | None) -> Listing:
    """Every candidate image of ``cfg.input`` in the wanted categories (``None``: all).

    ``tree`` and ``fmt`` are what :func:`open_input` gives for ``cfg``.
    """
    extensions = cfg.source.extensions
    if fmt == "places365":
        return list_places365(tree, cfg.source, wanted, extensions)
    if fmt == "folder":
        listing = list_folder(tree, extensions)
    elif fmt == "paths":
        listing = list_paths(tree, cfg.image_root)
    else:
        listing = list_parquet(tree, cfg.source, cfg.image_root)
    if wanted is not None:
        keep = pa.array(wanted, pa.string())
        present = set(listing.table.column("category").to_pylist())
        listing.table = listing.table.filter(pc.is_in(listing.table.column("category"), value_set=keep))
        listing.missing_categories = [c for c in wanted if c not in present]
    return listing
