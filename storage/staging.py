"""The staging area of the episode being recorded: ``<root>/.staging/episode-XXXXXX/``.

It holds ``recording.json`` (what is being recorded: task, metadata, schema, encoder), one fragmented
MP4 per camera (written by the encoders) and ``frames.arrows``, an Arrow IPC *stream* of the frame rows
appended in batches by a background thread. Both formats stay readable up to their last complete
fragment / batch after a kill -9, which is what lets fsck recover an interrupted episode. Nothing here
is ever read by lerobot, and nothing here is fsync'd while recording (a killed process loses nothing
the kernel already has; durability is established at save).
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from storage.features import FeatureSpec
from storage.tables import table_columns, user_batch, user_schema
from storage.video import lower_thread_priority

RECORDING = "recording.json"
ROWS = "frames.arrows"
COMMIT_DIR = "commit"
COMMIT_MANIFEST = "COMMIT.json"


def video_staging_name(key: str) -> str:
    return f"{key}.frag.mp4"


class RowLog:
    """Appends row batches to ``frames.arrows`` on its own thread; ``append`` never blocks."""

    def __init__(self, path: Path, features: Mapping[str, FeatureSpec]) -> None:
        self._features = {k: s for k, s in features.items() if not s.is_video}
        self._schema = user_schema(features)
        self._path = path
        self._queue: queue.Queue[dict[str, list[np.ndarray]] | None] = queue.Queue()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="staging-rows", daemon=True)
        self._thread.start()

    def append(self, columns: dict[str, list[np.ndarray]]) -> None:
        self._queue.put(columns)

    def _run(self) -> None:
        lower_thread_priority(10)
        sink = None
        writer = None
        try:
            sink = pa.OSFile(str(self._path), "wb")
            writer = pa.ipc.new_stream(sink, self._schema)
            while (item := self._queue.get()) is not None:
                if self.error is not None:
                    continue
                cols = {k: np.stack(v) for k, v in item.items()}
                writer.write_batch(user_batch(self._features, cols))
                sink.flush()
        except Exception as exc:  # staging rows are only for crash recovery; reported, not fatal
            self.error = exc
            while self._queue.get() is not None:
                pass
        finally:
            with contextlib.suppress(Exception):
                if writer is not None:
                    writer.close()
            with contextlib.suppress(Exception):
                if sink is not None:
                    sink.close()

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()


def read_rows(path: Path) -> tuple[dict[str, np.ndarray], int]:
    """Rows of a (possibly truncated) ``frames.arrows``: every complete batch, as numpy columns."""
    batches = []
    try:
        with pa.OSFile(str(path), "rb") as f:
            reader = pa.ipc.open_stream(f)
            while True:
                try:
                    batches.append(reader.read_next_batch())
                except StopIteration:
                    break
                except (pa.ArrowInvalid, OSError, EOFError):
                    break  # truncated tail of a killed recorder
            schema = reader.schema
    except (pa.ArrowInvalid, OSError, EOFError):
        return {}, 0
    table = pa.Table.from_batches(batches, schema=schema)
    return table_columns(table), table.num_rows


def staged_episode_dirs(root: Path) -> list[Path]:
    base = root / ".staging"
    return sorted(p for p in base.glob("episode-*") if p.is_dir()) if base.is_dir() else []


def recording_record(*, episode_index: int, task: str, metadata: dict[str, Any], fps: int,
                     video: dict[str, Any], started_wall_s: float) -> dict[str, Any]:
    return {"episode_index": episode_index, "task": task, "metadata": metadata, "fps": fps,
            "video": video, "started_wall_s": started_wall_s}
