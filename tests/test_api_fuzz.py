"""Schemathesis over the OpenAPI schema, for every role: no server error, no response outside the
schema (status, content type, body). Examples are bounded (``FUZZ_EXAMPLES`` per operation and
role) so the run takes a minute or two on a loaded machine."""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from schemathesis.checks import (  # noqa: E402
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from server.app import ServerSettings, create_app  # noqa: E402
from server.runtime import RuntimeConfig  # noqa: E402
from server.testing import add_user  # noqa: E402

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "5"))
ROLES = ("none", "annotator", "operator", "admin")
# An endless MJPEG stream has no end to validate; the auth matrix test covers its access rules.
SKIP = ("/api/streams/{name}.mjpg",)
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory):
    """The station behind a real uvicorn on loopback (requests cross HTTP, as an attacker's would)."""
    import uvicorn

    data = tmp_path_factory.mktemp("fuzz")
    headers = {"none": {}, "annotator": add_user(data, "ann", "annotator"),
               "operator": add_user(data, "op", "operator"), "admin": add_user(data, "adm", "admin")}
    app = create_app(ServerSettings(runtime=RuntimeConfig(data_dir=data)))
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           ws="websockets-sansio"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.1)
    yield app, f"http://127.0.0.1:{port}", headers
    server.should_exit = True
    thread.join(30)


@pytest.mark.parametrize("role", ROLES)
def test_fuzz_openapi_for_role(station, role: str) -> None:
    app, base_url, headers = station
    schema = schemathesis.openapi.from_dict(app.openapi())
    failures: list[str] = []
    calls = 0
    for result in schema.get_all_operations():
        operation = result.ok()
        if operation.path in SKIP:
            continue

        @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy())
        def run(case) -> None:
            nonlocal calls
            calls += 1
            try:
                case.call_and_validate(base_url=base_url, headers=headers[role], checks=CHECKS, timeout=30)
            except (Exception, BaseExceptionGroup) as exc:  # collect every failing operation
                failures.append(f"{case.method} {case.formatted_path}: {str(exc)[:300]}")

        run()
    assert calls > 0
    assert not failures, "\n".join(sorted(set(failures))[:20])
