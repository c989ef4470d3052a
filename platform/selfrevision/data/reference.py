"""The authors' validation data, fetched from their public release at run time.

The paper's authors publish their evaluation inputs in the ``validation-data/`` folder of
https://github.com/chan0park/SelfReVision: ``vlm_dev_100.csv`` (100 Places365 validation pairs;
the Places photos themselves are not in the release), ``block_eval.csv`` with ``block_images/``
(14 goals x 5 block scenes) and ``hamster_eval.csv`` with ``hamster_eval_images/``. Nothing of it
is copied into this repository; one command puts it in a folder::

    python -m selfrevision.data.reference fetch --out data/reference
    python jobs/distill.py input=data/reference/block_eval.csv image_root=data/reference

Files come from one pinned commit of the release, so their content never changes under a run;
each is checked against its SHA-256 (where it is listed) before it is written, writes are atomic,
and a rerun downloads only what is missing or differs. ``--base-url`` points at a mirror.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from collections.abc import Iterable
from pathlib import Path

import httpx

from selfrevision.io.atomic import write_bytes_atomic

RELEASE_COMMIT = "3aaadda60b5cce34f400b1b7cf198f09a885de4a"
BASE_URL = f"https://raw.githubusercontent.com/chan0park/SelfReVision/{RELEASE_COMMIT}/validation-data"

# Release path -> SHA-256 of its content at RELEASE_COMMIT (None: not pinned, fetched as published).
MANIFEST: dict[str, str | None] = {
    "vlm_dev_100.csv": "e94483e2c78ab76d17ef15461f85006251e54549ed3450bc86cdd5d33cf86879",
    "block_eval.csv": "bdd4d922a0ad82e90988bea2b5fccc520d7500b1d46df76a8c5845d4934639f7",
    "hamster_eval.csv": "c428bf485bc5584b5e9216ef5dbd9d289936915284d3f1ec9b4499c1305ea36e",
    "block_images/place-blocks_0.png": "7bd0028e8fce12dd698010c3db0975b475991fc9c21b412e2d93758481351012",
    "block_images/place-blocks_1.png": "6f983c5b635f68c035807819c0ebed58be7f28aa1b08b283397bef9389f194dd",
    "block_images/place-blocks_2.png": "dcb3ec2faa0258bc18aa76820503b65ca0453e7f6b805a1a27b49b01dca1654d",
    "block_images/place-blocks_3.png": "6c719ce9818a634ed61031c0be166e0e8e05425104f2e6364415123f8d74513a",
    "block_images/place-blocks_4.png": "f1a5458a64bdd7b3e0d8dff16209e1a3c730bb5b00f82fae014662e210a408cb",
    "block_images/place-blocks_8_0.png": "21fd36bf33073752f0b0fb11bc384ab1d804e893f451464b607d90f92394056a",
    "block_images/place-blocks_8_1.png": "fbc5cf4429511aee397380364055789cc52c24426965a9f9baff04ccdb904851",
    "block_images/place-blocks_8_2.png": "f8294db95ad58ad0cb1ddd9e28ddddb16a6cc6b72d7d95b3a014fa4e552a6e64",
    "block_images/place-blocks_8_3.png": "15fd86c7620e41939cf2e9be0f7bfea5b68885e3cab96dd8227930a8ed66ad4a",
    "block_images/place-blocks_8_4.png": "39e2b56363aa9912443d7ce98e436868e3c7ff8378fe86f36d20543e9fa589d4",
    **{f"hamster_eval_images/{name}.jpg": None for name in (
        "kitchen_clean_the_bowl", "kitchen_clean_the_bowl2", "kitchen_clean_the_counter",
        "kitchen_clean_the_counter2", "kitchen_make_cup_tea", "kitchen_pack_a_lunch", "kitchen_pack_kids_toys",
        "trash_clean_the_trash", "workshop_charge_the_phone", "workshop_clean_the_table",
        "workshop_hammer_the_nail", "workshop_water_the_plant")},
}


class FetchError(RuntimeError):
    """A file could not be fetched, or its content is not the published one."""


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _current(path: Path, digest: str | None) -> bool:
    """Already fetched: present, and the published content where that is pinned."""
    return path.is_file() and path.stat().st_size > 0 and (digest is None or sha256(path.read_bytes()) == digest)


def fetch(out: str | Path, base_url: str = BASE_URL, manifest: dict[str, str | None] | None = None,
          only: Iterable[str] | None = None, retries: int = 3, timeout_s: float = 60.0) -> dict[str, list[str]]:
    """Download the release's files into ``out`` (same layout); returns what was fetched and skipped.

    ``only``: release paths or folder prefixes (``block_images/``) to restrict to. Connection errors
    are retried ``retries`` times by httpx's transport; an HTTP error or a checksum mismatch raises
    :class:`FetchError` naming the file, and nothing is written for it.
    """
    out = Path(out)
    files = manifest if manifest is not None else MANIFEST
    if only is not None:
        wanted = list(only)
        files = {name: digest for name, digest in files.items() if any(name.startswith(w) for w in wanted)}
        if not files:
            raise FetchError(f"nothing in the release matches {', '.join(wanted)}")
    done: dict[str, list[str]] = {"fetched": [], "skipped": []}
    transport = httpx.HTTPTransport(retries=retries)
    with httpx.Client(transport=transport, timeout=timeout_s, follow_redirects=True) as client:
        for name, digest in files.items():
            target = out / name
            if _current(target, digest):
                done["skipped"].append(name)
                continue
            url = f"{base_url.rstrip('/')}/{name}"
            try:
                response = client.get(url)
            except httpx.HTTPError as exc:
                raise FetchError(f"{name}: cannot download {url}: {type(exc).__name__}: {exc}") from None
            if response.status_code != 200:
                raise FetchError(f"{name}: cannot download {url}: HTTP {response.status_code}")
            data = response.content
            if not data or (digest is not None and sha256(data) != digest):
                raise FetchError(f"{name}: the content from {url} is not the published file "
                                 f"(sha256 {sha256(data)}, expected {digest or 'a non-empty file'})")
            write_bytes_atomic(target, data)
            done["fetched"].append(name)
    return done


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m selfrevision.data.reference", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    get = commands.add_parser("fetch", help="download the authors' validation data into a folder")
    get.add_argument("--out", required=True, help="the folder to fill (the release's layout)")
    get.add_argument("--base-url", default=BASE_URL, help="where validation-data/ is served (default: the release)")
    get.add_argument("--only", nargs="+", metavar="PATH", help="release paths or folder prefixes, e.g. block_")
    args = parser.parse_args(argv)
    try:
        done = fetch(args.out, base_url=args.base_url, only=args.only)
    except FetchError as exc:
        print(f"reference fetch: {exc}", file=sys.stderr)
        return 1
    out = Path(args.out).resolve()
    print(f"reference fetch: {len(done['fetched'])} fetched, {len(done['skipped'])} already there, in {out}; "
          f"use e.g. input={out / 'block_eval.csv'} image_root={out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
