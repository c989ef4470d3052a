"""Reading a finished run's folder, local or on an object store, the same way."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import pyarrow.fs as pafs

from selfrevision.io.filesystems import join_uri, read_bytes, resolve_filesystem


@dataclass
class RunDir:
    """A run's folder: ``location`` is a local path or a URI (``s3://bucket/runs/name``)."""

    location: str

    def __post_init__(self) -> None:
        self.fs, self.root = resolve_filesystem(self.location)

    def uri(self, *parts: str) -> str:
        return join_uri(self.location, *parts)

    def _info(self, *parts: str) -> pafs.FileInfo:
        return self.fs.get_file_info(join_uri(self.root, *parts) if parts else self.root)

    def is_dir(self, *parts: str) -> bool:
        return self._info(*parts).type == pafs.FileType.Directory

    def exists(self, *parts: str) -> bool:
        return self._info(*parts).type == pafs.FileType.File

    def read_bytes(self, *parts: str) -> bytes:
        return read_bytes(self.uri(*parts))

    def open(self, *parts: str) -> pafs.NativeFile:
        """A random-access file (what ``pyarrow.parquet.ParquetFile`` streams from)."""
        return self.fs.open_input_file(join_uri(self.root, *parts))

    def text(self, *parts: str) -> str | None:
        return self.read_bytes(*parts).decode() if self.exists(*parts) else None

    def json(self, *parts: str) -> Any:
        text = self.text(*parts)
        return None if text is None else json.loads(text)

    def subdirs(self, *parts: str) -> list[str]:
        """Names of the folders directly under ``parts`` (sorted)."""
        if not self.is_dir(*parts):
            return []
        base = join_uri(self.root, *parts) if parts else self.root
        infos = self.fs.get_file_info(pafs.FileSelector(base, recursive=False))
        return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory)

    def files(self, *parts: str, recursive: bool = False) -> list[pafs.FileInfo]:
        """The files under ``parts`` (paths inside :attr:`fs`, with sizes and mtimes)."""
        if not self.is_dir(*parts):
            return []
        base = join_uri(self.root, *parts) if parts else self.root
        infos = self.fs.get_file_info(pafs.FileSelector(base, recursive=recursive))
        return sorted((i for i in infos if i.type == pafs.FileType.File), key=lambda i: i.path)
