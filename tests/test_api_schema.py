"""Schemathesis against the topside's own OpenAPI document: generated requests
(valid and invalid) to every operation of a real topside process over HTTP on
loopback never get a 5xx. Kept small (a few examples per operation) so the file
runs in well under a minute.

A few stored map versions are uploaded first so that the version paths and the
current map exist; the live event stream (SSE, never ends) is left out.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MAP = {
    "format": "tagdock-map",
    "version": 1,
    "frame_id": "map",
    "family": "tag36h11",
    "tags": [
        {"id": 0, "size": 0.15, "position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]},
        {"id": 5, "size": 0.15, "position": [1, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]},
    ],
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def topside(tmp_path_factory) -> str:
    """A topside process (HTTP and Zenoh on loopback, no viewer); its base URL."""
    data = tmp_path_factory.mktemp("topside-data")
    port = _free_port()
    cmd = [
        sys.executable, "-m", "topside.server", "--host", "127.0.0.1", "--port", str(port),
        "--listen", f"tcp/127.0.0.1:{_free_port()}", "--no-viewer", "--data", str(data),
    ]  # fmt: skip
    log = (data / "topside.log").open("w")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 30
        while True:
            assert proc.poll() is None, (data / "topside.log").read_text()
            try:
                if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < end, "the topside did not come up in 30 s"
            time.sleep(0.2)
        for _ in range(2):
            assert httpx.put(f"{url}/api/map", json=MAP, timeout=10).status_code == 200
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    assert proc.returncode is not None


def _openapi() -> dict:
    """The topside's OpenAPI document, from the app itself (nothing is started), so
    the operations are known when pytest collects; requests go to the live process."""
    from topside.server import create_app
    from topside.settings import TopsideSettings

    return create_app(TopsideSettings(zenoh=False, viewer=False)).openapi()


# schemathesis.pytest.from_fixture fails under pytest 9 (it reads Function._nodeid).
schema = schemathesis.openapi.from_dict(_openapi()).exclude(path="/api/events")


@schema.parametrize()
@settings(
    max_examples=int(os.environ.get("TAGDOCK_SCHEMA_EXAMPLES", "12")),
    deadline=None,
    suppress_health_check=list(HealthCheck),
)
def test_no_operation_answers_with_a_server_error(case, topside):
    response = case.call(base_url=topside, timeout=20)
    case.validate_response(response, checks=[not_a_server_error])
    content_type = (response.headers.get("content-type") or [""])[0]  # header lists
    if response.status_code >= 400 and content_type.startswith("application/json"):
        body = response.json()
        assert isinstance(body, dict) and "detail" in body, body


def test_the_schema_covers_the_contract(topside):
    served = httpx.get(f"{topside}/openapi.json", timeout=10).json()
    assert served["paths"].keys() == _openapi()["paths"].keys()  # we fuzz what is served
    paths = set(served["paths"])
    contract = {
        "/api/health", "/api/status", "/api/map", "/api/maps", "/api/maps/{version}",
        "/api/remap", "/api/remap/{job}", "/api/trajectory", "/api/dropouts",
    }  # fmt: skip
    assert contract <= paths, contract - paths


def test_stored_versions_survive_the_fuzzing(topside):
    """Runs after the fuzzing (file order): the two uploaded versions are intact."""
    versions = httpx.get(f"{topside}/api/maps", timeout=10).json()
    assert len(versions) >= 2
    first = httpx.get(f"{topside}/api/maps/{versions[0]['version']}", timeout=10).json()
    assert [t["id"] for t in first["tags"]] == [0, 5]
    json.dumps(first)
