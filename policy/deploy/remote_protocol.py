"""Wire format between the station and a policy server process (stdlib + numpy only, so the server
side also runs in the separate lerobot environment).

One message = 8-byte big-endian length, then that many bytes: a 4-byte big-endian JSON header
length, the UTF-8 JSON header, and an ``np.savez`` archive of the message's arrays (possibly empty).
No pickle: a message can carry only JSON values and plain numeric arrays.
"""

from __future__ import annotations

import io
import json
import socket
import struct
from typing import Any

import numpy as np

MAX_MESSAGE_BYTES = 256 * 1024 * 1024


class ProtocolError(RuntimeError):
    """The peer sent something that is not a message, or closed the connection."""


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            raise ProtocolError("connection closed")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def send_message(
    sock: socket.socket, header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None
) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in (arrays or {}).items()})
    head = json.dumps(header).encode()
    body = struct.pack(">I", len(head)) + head + buf.getvalue()
    sock.sendall(struct.pack(">Q", len(body)) + body)


def recv_message(sock: socket.socket) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    (size,) = struct.unpack(">Q", _recv_exact(sock, 8))
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {size} bytes exceeds {MAX_MESSAGE_BYTES}")
    body = _recv_exact(sock, size)
    (head_len,) = struct.unpack(">I", body[:4])
    try:
        header = json.loads(body[4 : 4 + head_len])
        with np.load(io.BytesIO(body[4 + head_len :]), allow_pickle=False) as archive:
            arrays = {k: archive[k] for k in archive.files}
    except (ValueError, OSError) as exc:
        raise ProtocolError(f"malformed message: {exc}") from None
    if not isinstance(header, dict):
        raise ProtocolError("message header is not an object")
    return header, arrays
