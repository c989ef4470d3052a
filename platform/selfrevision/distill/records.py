"""What a distill run writes: the shard schema every reader of a distill run imports.

The distill job's actors write these columns, in this order, into ``<run_dir>/<model>/shards/``;
the train job, the evaluate job's distill sources and the run report read them. A reader names the
columns it needs with :func:`shard_columns`, which rejects a name the schema lacks, so a renamed
column fails where it is read instead of reading as missing.
"""

from __future__ import annotations

import pyarrow as pa

# The columns every distill shard has, in order (an explicit schema keeps all-error shards and
# normal shards readable as one dataset).
SHARD_SCHEMA = pa.schema([
    ("example_id", pa.string()),
    ("pair_id", pa.string()),
    ("model", pa.string()),
    ("strategy", pa.string()),
    ("image_path", pa.string()),
    # Only for inputs that came as bytes (no path to point at): training needs the image itself.
    ("image_bytes", pa.binary()),
    ("request", pa.string()),
    ("source", pa.string()),
    ("category", pa.string()),
    ("reference_plan", pa.string()),
    ("p0", pa.string()),
    ("final_plan", pa.string()),
    ("improved", pa.bool_()),
    ("rounds", pa.int32()),
    ("n_calls", pa.int32()),
    ("prompt_tokens", pa.int64()),
    ("completion_tokens", pa.int64()),
    ("wall_time_s", pa.float64()),
    ("engine_time_s", pa.float64()),
    ("p0_parsed", pa.bool_()),
    ("final_parsed", pa.bool_()),
    ("flags", pa.string()),
    ("trace", pa.string()),
    ("error", pa.string()),
    ("node_id", pa.string()),
    # When the example's result was made (UNIX seconds; the actor's clock): the report's "examples
    # finished over the run". Null in shards written before the column existed.
    ("finished_at", pa.float64()),
    # The example's share of its replica's engine-busy time (LoopResult.engine_busy_s); summed over a
    # run, the time the engines had calls in flight. Null in shards written before the column existed.
    ("engine_busy_s", pa.float64()),
])


def shard_columns(*names: str) -> list[str]:
    """``names`` as a column list, each checked against :data:`SHARD_SCHEMA`."""
    unknown = [n for n in names if n not in SHARD_SCHEMA.names]
    if unknown:
        raise KeyError(f"not distill shard columns: {unknown}")
    return list(names)


# The small rows an actor hands back to the driver for each example it wrote (never plans or traces).
SUMMARY_COLUMNS = shard_columns("example_id", "model", "error", "improved", "rounds", "n_calls", "prompt_tokens",
                                "completion_tokens", "wall_time_s", "engine_time_s", "node_id")
# The input pair's columns a shard row carries through unchanged.
PASSTHROUGH = shard_columns("pair_id", "image_path", "source", "category", "reference_plan")
