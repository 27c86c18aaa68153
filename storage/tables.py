"""Arrow tables of the dataset's parquet files: frame data, one episodes-metadata row, tasks.

Schemas match what lerobot 0.6.1 writes: ``(1,)`` features are plain scalar columns, 1-D features are
``fixed_size_list``; the episodes row has lerobot's exact column set and order (lerobot's ``resume``
appends its own rows and fails on a different column set); tasks.parquet carries pandas index
metadata so ``pd.read_parquet`` restores the ``task`` index (without it lerobot returns an int task).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from storage.features import DEFAULT_FEATURES, FeatureSpec
from storage.stats import STAT_KEYS, Stats

PARQUET_OPTIONS: dict[str, Any] = {"compression": "snappy", "use_dictionary": True}


def warm_up() -> None:
    """Run pyarrow's first-use work now: the first ``pa.array`` of a numpy array imports pandas
    (pyarrow's pandas shim), ~0.5-1 s of import under the GIL. Left to the first frame batch of the
    first episode, that import held up the 25 Hz loop's thread in the same process (issue #19:
    4-35 late ticks in the first recording window, none in later ones)."""
    pa.array(np.zeros(1, dtype=np.float32))


def _arrow_type(spec: FeatureSpec | Mapping[str, Any]) -> pa.DataType:
    dtype = spec.dtype if isinstance(spec, FeatureSpec) else spec["dtype"]
    shape = tuple(spec.shape if isinstance(spec, FeatureSpec) else spec["shape"])
    base = pa.from_numpy_dtype(np.dtype(dtype))
    return base if shape == (1,) else pa.list_(base, shape[0])


def data_schema(features: Mapping[str, FeatureSpec]) -> pa.Schema:
    fields = [pa.field(k, _arrow_type(s)) for k, s in features.items() if not s.is_video]
    fields += [pa.field(k, _arrow_type(v)) for k, v in DEFAULT_FEATURES.items()]
    return pa.schema(fields)


def user_schema(features: Mapping[str, FeatureSpec]) -> pa.Schema:
    """Staging rows: the caller's non-video features only."""
    return pa.schema([pa.field(k, _arrow_type(s)) for k, s in features.items() if not s.is_video])


def column(values: np.ndarray, typ: pa.DataType) -> pa.Array:
    if pa.types.is_fixed_size_list(typ):
        flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=typ.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, typ.list_size)
    return pa.array(np.asarray(values).reshape(-1), type=typ)


def user_batch(features: Mapping[str, FeatureSpec], columns: Mapping[str, np.ndarray]) -> pa.RecordBatch:
    schema = user_schema(features)
    return pa.RecordBatch.from_arrays([column(columns[f.name], f.type) for f in schema], schema=schema)


def data_table(features: Mapping[str, FeatureSpec], columns: Mapping[str, np.ndarray], *, fps: int,
               episode_index: int, first_index: int, task_index: int) -> pa.Table:
    """One episode's frames with lerobot's five default columns filled in."""
    n = len(next(iter(columns.values()))) if columns else 0
    frame_index = np.arange(n, dtype=np.int64)
    full = dict(columns)
    full["timestamp"] = (frame_index / fps).astype(np.float32)
    full["frame_index"] = frame_index
    full["episode_index"] = np.full(n, episode_index, dtype=np.int64)
    full["index"] = np.arange(first_index, first_index + n, dtype=np.int64)
    full["task_index"] = np.full(n, task_index, dtype=np.int64)
    schema = data_schema(features)
    return pa.Table.from_arrays([column(full[f.name], f.type) for f in schema], schema=schema)


def table_columns(table: pa.Table) -> dict[str, np.ndarray]:
    """Parquet/Arrow columns back as numpy: (N,) for scalars, (N, D) for fixed-size lists."""
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        typ = col.type
        if pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ):
            flat = col.flatten().to_numpy(zero_copy_only=False)
            width = typ.list_size if pa.types.is_fixed_size_list(typ) else (len(flat) // max(1, len(col)))
            out[name] = flat.reshape(len(col), width)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


# --- meta/episodes row --------------------------------------------------------------------------------

def _stat_type(stat: str, is_video: bool) -> pa.DataType:
    if stat == "count":
        return pa.list_(pa.int64())
    if is_video:
        return pa.list_(pa.list_(pa.list_(pa.float64())))
    return pa.list_(pa.float64())


def episode_row(*, episode_index: int, tasks: Sequence[str], length: int, data_loc: tuple[int, int],
                from_index: int, video_locs: Mapping[str, tuple[int, int]], video_duration_s: float,
                stats: Mapping[str, Stats], stats_order: Sequence[str], video_keys: Sequence[str],
                meta_loc: tuple[int, int]) -> pa.Table:
    """The one-row ``meta/episodes/.../file-XXX.parquet`` of an episode (lerobot's column order)."""
    cols: list[tuple[str, pa.DataType, Any]] = [
        ("episode_index", pa.int64(), episode_index),
        ("tasks", pa.list_(pa.string()), list(tasks)),
        ("length", pa.int64(), length),
        ("data/chunk_index", pa.int64(), data_loc[0]),
        ("data/file_index", pa.int64(), data_loc[1]),
        ("dataset_from_index", pa.int64(), from_index),
        ("dataset_to_index", pa.int64(), from_index + length),
    ]
    for key in video_keys:
        chunk, file = video_locs[key]
        cols += [(f"videos/{key}/chunk_index", pa.int64(), chunk),
                 (f"videos/{key}/file_index", pa.int64(), file),
                 (f"videos/{key}/from_timestamp", pa.float64(), 0.0),
                 (f"videos/{key}/to_timestamp", pa.float64(), video_duration_s)]
    for key in stats_order:
        for stat in STAT_KEYS:
            value = np.asarray(stats[key][stat]).tolist()
            cols.append((f"stats/{key}/{stat}", _stat_type(stat, key in video_keys), value))
    cols += [("meta/episodes/chunk_index", pa.int64(), meta_loc[0]),
             ("meta/episodes/file_index", pa.int64(), meta_loc[1])]
    schema = pa.schema([pa.field(n, t) for n, t, _ in cols])
    return pa.Table.from_arrays([pa.array([v], type=t) for _, t, v in cols], schema=schema)


def stats_from_row(row: Mapping[str, Any]) -> dict[str, Stats]:
    """Per-feature stats back from an episodes row's ``stats/<feature>/<stat>`` columns."""
    out: dict[str, Stats] = {}
    for name, value in row.items():
        if not name.startswith("stats/"):
            continue
        feature, stat = name[len("stats/"):].rsplit("/", 1)
        dtype = np.int64 if stat == "count" else np.float64
        out.setdefault(feature, {})[stat] = np.asarray(value, dtype=dtype)
    return out


# --- meta/tasks.parquet -------------------------------------------------------------------------------

def tasks_table(tasks: Sequence[str]) -> pa.Table:
    """tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=Index(tasks, name="task"))``."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",
    }
    schema = pa.schema([pa.field("task_index", pa.int64()), pa.field("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    arrays = [pa.array(range(len(tasks)), type=pa.int64()), pa.array(list(tasks), pa.string())]
    return pa.Table.from_arrays(arrays, schema=schema)


def read_tasks(path: Any) -> list[str]:
    """Task strings in ``task_index`` order (also reads files written by pandas/lerobot)."""
    table = pq.read_table(path)
    names = table.column("task").to_pylist()
    idx = table.column("task_index").to_pylist()
    tasks = [""] * len(names)
    for i, name in zip(idx, names, strict=True):
        tasks[i] = name
    return tasks


def write_parquet(table: pa.Table, path: Any) -> None:
    pq.write_table(table, path, **PARQUET_OPTIONS)
