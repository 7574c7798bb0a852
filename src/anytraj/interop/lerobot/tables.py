"""Arrow columns and parquet files, both ways: LeRobot's fixed-size list columns, meta/tasks.parquet
as LeRobot (pandas) writes it, and columns and schemas read back with clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from anytraj.interop.lerobot.layout import fail


def fixed_list(values: np.ndarray) -> pa.Array:
    """(n, D) -> a fixed-size list column (what LeRobot's `Sequence(length=D)` features are)."""
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(values).reshape(-1)), values.shape[1])


def task_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as LeRobot writes it (a pandas frame: task_index, indexed by the task text),
    with the pandas metadata that makes `pd.read_parquet` give back that index."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": pa.array(tasks, pa.string())}
    )
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def read_schema(file: Path) -> pa.Schema:
    try:
        return pq.read_schema(file)
    except (pa.ArrowInvalid, OSError) as e:
        fail(file, f"not a readable parquet file ({e})")


def column_values(column: pa.ChunkedArray | pa.Array, width: int, where: str) -> np.ndarray:
    """A parquet column -> (n, width) numpy: fixed-size or variable lists of `width` values, or scalars
    when width is 1."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if arr.null_count:
        fail(where, f"{arr.null_count} null rows; expected a value in every frame")
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        if pa.types.is_fixed_size_list(arr.type):
            if arr.type.list_size != width:
                fail(where, f"expected lists of {width} values (the declared shape), found {arr.type.list_size}")
        else:
            lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
            bad = np.flatnonzero(lengths != width)
            if len(bad):
                fail(
                    where,
                    f"expected lists of {width} values (the declared shape), found {lengths[bad[0]]} in row {bad[0]}",
                )
        values = arr.flatten()
        if pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
            fail(where, f"expected a list of numbers per frame, found {arr.type}")
        return values.to_numpy(zero_copy_only=False).reshape(len(arr), width)
    if width != 1:
        fail(where, f"expected lists of {width} values (the declared shape), found scalars of {arr.type}")
    return arr.to_numpy(zero_copy_only=False).reshape(-1, 1)
