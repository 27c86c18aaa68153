"""Where the control loop's CSV step logs live beside a dataset, and the copy kept per episode.

``<dataset>/steplogs/episode_NNNNNN.csv`` is the step log of the loop that ran while episode NNNNNN
was recorded (the paper's timing logs), from the loop's first step, so ``reflex-station replay``
rebuilds the controller from its header and reproduces every step. ``collect`` runs one loop per
episode, so its log is the episode's own. The live station's loop runs for a whole scene and
writes ``steplogs/session-*.csv``; each save copies that log's complete rows so far to the
episode's file (its last rows are the episode's; the episode record names the file). The folder
is outside LeRobot's ``meta``/``data``/``videos``, so lerobot and ``fsck`` leave it alone.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

STEPLOG_DIR = "steplogs"


def episode_log_name(episode_index: int) -> str:
    return f"{STEPLOG_DIR}/episode_{int(episode_index):06d}.csv"


def session_log_path(dataset_root: Path, generation: int, now_s: float | None = None) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if now_s is None else now_s))
    return Path(dataset_root) / STEPLOG_DIR / f"session-{stamp}-{os.getpid()}-g{generation}.csv"


def copy_complete_rows(src: Path, dst: Path) -> int:
    """Copy ``src`` up to its last complete line to ``dst`` (atomically); returns the bytes copied.

    The loop's writer flushes every 0.5 s from its own thread, so the file may end in a partial row;
    a replayable log holds whole rows only."""
    data = Path(src).read_bytes()
    end = data.rfind(b"\n") + 1
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data[:end])
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, dst)
    return end
