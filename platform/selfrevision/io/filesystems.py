"""One way to reach any path: local folders, ``file://`` and object stores (s3://, gs://, ...).

pyarrow's own file systems come first; any other fsspec protocol (``memory://`` in tests, say) is
wrapped for pyarrow. Object stores resolve a bucket's region when a file system is created, which
must not happen once per image, so :func:`read_bytes` keeps one file system per bucket per process.

S3 requests that fail transiently (503 SlowDown, 500, throttling, dropped connections) are retried
by the AWS SDK inside pyarrow with exponential backoff. pyarrow allows 3 attempts, which a store
shedding load (one request in ten refused, say) exhausts within a few hundred requests, and a run
makes that many; every S3 file system made here allows ``AWS_MAX_ATTEMPTS`` attempts (the AWS
SDKs' own variable; default :data:`S3_MAX_ATTEMPTS`). pyarrow drops the retry strategy when it
pickles a file system, so a process that needs it resolves its own (as the shard writers do);
Ray Data's parquet reads resolve theirs with pyarrow's default.
"""

from __future__ import annotations

import functools
import os
import posixpath
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from selfrevision.errors import ConfigError

S3_MAX_ATTEMPTS = 10


def is_remote(uri: str | Path) -> bool:
    """Whether ``uri`` names a file system other than the local one (``s3://``, ``gs://``, ...)."""
    text = str(uri)
    return "://" in text and not text.startswith("file://")


def join_uri(base: str, *parts: str) -> str:
    """``base`` (a local path or a URI, ``file://`` too) with ``parts`` appended, ``/``-separated as URIs are."""
    return posixpath.join(base.rstrip("/"), *parts) if "://" in base else str(Path(base).joinpath(*parts))


def resolve_filesystem(uri: str) -> tuple[pafs.FileSystem, str]:
    """The file system holding ``uri`` and the path inside it."""
    if "://" not in uri:
        return pafs.LocalFileSystem(), str(Path(uri).expanduser().resolve())
    try:
        fs, path = pafs.FileSystem.from_uri(uri)
    except (pa.ArrowInvalid, ValueError):
        import fsspec

        protocol = uri.split("://", 1)[0]
        try:
            fs = fsspec.filesystem(protocol)
        except (ImportError, ValueError) as exc:
            raise ConfigError(f"{uri!r}: no file system for {protocol}:// ({exc})") from None
        return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), fs._strip_protocol(uri)
    if isinstance(fs, pafs.S3FileSystem):
        fs = _with_retries(fs)
    return fs, path


def _with_retries(fs: pafs.S3FileSystem) -> pafs.S3FileSystem:
    """``fs`` (its region, endpoint and credentials as resolved from the URI) allowing ``AWS_MAX_ATTEMPTS`` attempts."""
    text = os.environ.get("AWS_MAX_ATTEMPTS") or str(S3_MAX_ATTEMPTS)
    if not text.isdigit() or int(text) < 1:
        raise ConfigError(f"AWS_MAX_ATTEMPTS: got {text!r}; expected a whole number of attempts, at least 1")
    options = fs.__reduce__()[1][0]  # the options pyarrow pickles the file system with
    return pafs.S3FileSystem(**options, retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=int(text)))


@functools.lru_cache(maxsize=64)
def _bucket_filesystem(scheme_and_bucket: str, endpoint: str | None) -> tuple[pafs.FileSystem, str]:
    """``endpoint`` is part of the key only: the same bucket name behind another endpoint (a new
    local test server, another S3-compatible store) is another file system."""
    return resolve_filesystem(scheme_and_bucket)


def read_bytes(uri: str) -> bytes:
    """The bytes of a local path or URI (raises FileNotFoundError / OSError like ``open``)."""
    if not is_remote(uri):
        return Path(uri.removeprefix("file://")).read_bytes()
    scheme, rest = uri.split("://", 1)
    bucket, _, key = rest.partition("/")
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    fs, root = _bucket_filesystem(f"{scheme}://{bucket}", endpoint)
    with fs.open_input_stream(posixpath.join(root, key) if key else root) as handle:
        return handle.read()
