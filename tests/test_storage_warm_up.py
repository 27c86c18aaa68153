"""The writer does pyarrow's first-use work when it opens, not in the first episode (issue #19)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

_PROGRAM = '''
import sys, tempfile
from pathlib import Path
from storage.features import reflex_state_names, station_features
from storage.video import VideoConfig
from storage.writer import DatasetWriter
before = "pandas" in sys.modules
writer = DatasetWriter(Path(tempfile.mkdtemp()) / "ds", station_features(),
                       enums={"reflex.state": reflex_state_names()}, video=VideoConfig(own_process=False))
print(before, "pandas" in sys.modules)
writer.close()
'''


def test_opening_a_writer_does_the_import_that_the_first_frame_batch_would_do() -> None:
    # A fresh interpreter: in the test session pandas is long imported. pyarrow's first pa.array
    # of a numpy array imports pandas (~0.5-1 s under the GIL), which held up the 25 Hz loop when
    # the staging thread did it in the middle of the first recorded episode.
    out = subprocess.run([sys.executable, "-c", _PROGRAM], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parent.parent, check=True)
    assert out.stdout.split()[-2:] == ["False", "True"], out.stdout + out.stderr
