"""Secret key files: 32 random bytes, hex, file mode 0600, created atomically on first use.

The labeling service's handle key (``<data dir>/labeling.key``) and the server's session-cookie key
are such files. Creation links a fully written temporary file into place, so two processes starting
at once agree on one key and a crash never leaves a half-written one.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

KEY_BYTES = 32
MIN_KEY_BYTES = 16


def load_or_create_key(path: Path) -> bytes:
    """The key stored at ``path``, creating it (``KEY_BYTES`` random bytes, mode 0600) if absent."""
    path = Path(path)
    if path.is_file():
        key = bytes.fromhex(path.read_text().strip())
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"{path}: labeling key too short")
        return key
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(secrets.token_hex(KEY_BYTES) + "\n")
    os.chmod(tmp, 0o600)
    try:
        os.link(tmp, path)  # fails if another process created it meanwhile: then use theirs
    except FileExistsError:
        pass
    finally:
        tmp.unlink()
    return bytes.fromhex(path.read_text().strip())
