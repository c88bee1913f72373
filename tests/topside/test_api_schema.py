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
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from tests.topside.support import topside_process
from topside.server import free_port

ROOT = Path(__file__).resolve().parents[2]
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


@pytest.fixture(scope="module")
def topside(tmp_path_factory) -> str:
    """A topside process (HTTP and Zenoh on loopback) with two stored maps; its URL."""
    data = tmp_path_factory.mktemp("topside-data")
    with topside_process(data, "--listen", f"tcp/127.0.0.1:{free_port()}") as url:
        for _ in range(2):
            assert httpx.put(f"{url}/api/map", json=MAP, timeout=10).status_code == 200
        yield url


def _openapi() -> dict:
    """The topside's OpenAPI document, from the app itself (nothing is started), so
    the operations are known when pytest collects; requests go to the live process."""
    from topside.server import create_app
    from topside.settings import TopsideSettings

    return create_app(TopsideSettings(zenoh=False, viewer=False)).openapi()


# schemathesis.pytest.from_fixture fails under pytest 9 (it reads Function._nodeid),
# and schema.parametrize() gives every operation the same node id, so that pytest-xdist
# ran one of them: one pytest parameter per operation, its cases drawn by Hypothesis.
schema = schemathesis.openapi.from_dict(_openapi()).exclude(path="/api/events")
OPERATIONS = [result.ok() for result in schema.get_all_operations()]


@pytest.mark.parametrize("operation", OPERATIONS, ids=[op.label for op in OPERATIONS])
def test_no_operation_answers_with_a_server_error(operation, topside):
    @given(case=operation.as_strategy())
    @settings(
        max_examples=int(os.environ.get("TAGDOCK_SCHEMA_EXAMPLES", "12")),
        deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    def check(case) -> None:
        response = case.call(base_url=topside, timeout=20)
        case.validate_response(response, checks=[not_a_server_error])
        content_type = (response.headers.get("content-type") or [""])[0]  # header lists
        if response.status_code >= 400 and content_type.startswith("application/json"):
            body = response.json()
            assert isinstance(body, dict) and "detail" in body, body

    check()


@pytest.mark.parametrize("method", ["GET", "POST"])
def test_a_version_too_large_for_sqlite_is_a_4xx(topside, method):
    suffix = "" if method == "GET" else "/publish"
    for version in (2**64, -(2**63) - 1, 2**63):
        r = httpx.request(method, f"{topside}/api/maps/{version}{suffix}", timeout=10)
        assert 400 <= r.status_code < 500, (version, r.status_code)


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


# --- HTTP hardening, tested from outside ------------------------------------------------


def _run_topside(tmp_path: Path, *flags: str, env: dict | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "topside.server", "--no-viewer", "--no-zenoh",
           "--data", str(tmp_path / "data"), "--port", str(free_port()), *flags]  # fmt: skip
    clean = {k: v for k, v in os.environ.items() if k != "TAGDOCK_TOKEN"}
    return subprocess.Popen(
        cmd, cwd=ROOT, env={**clean, **(env or {})}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_a_non_loopback_bind_without_a_token_is_refused(tmp_path):
    proc = _run_topside(tmp_path, "--host", "0.0.0.0")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode != 0
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "token" in lines[0].lower(), err


def test_a_token_guards_every_state_changing_request(tmp_path):
    token = "s3cret-token"
    with topside_process(tmp_path / "data", "--no-zenoh", env={"TAGDOCK_TOKEN": token}) as url:
        good = {"Authorization": f"Bearer {token}"}
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": token}):
            r = httpx.put(f"{url}/api/map", json=MAP, headers=headers, timeout=10)
            assert r.status_code == 401 and r.json()["detail"], r.text
            r = httpx.post(f"{url}/api/remap", json={}, headers=headers, timeout=10)
            assert r.status_code == 401
        assert httpx.get(f"{url}/api/maps", timeout=10).json() == []  # nothing stored
        assert httpx.get(f"{url}/api/status", timeout=10).status_code == 200  # reads are open
        r = httpx.put(f"{url}/api/map", json=MAP, headers=good, timeout=10)
        assert r.status_code == 200 and r.json()["version"] == 1


def test_uploads_past_the_limit_get_413_and_store_nothing(tmp_path):
    with topside_process(tmp_path / "data", "--no-zenoh", "--max-upload-bytes", "2000") as url:
        big = {**MAP, "metadata": {"pad": "x" * 5000}}
        r = httpx.put(f"{url}/api/map", json=big, timeout=10)
        assert r.status_code == 413 and r.json()["detail"]
        chunks = (b"x" * 1000 for _ in range(50))  # no Content-Length: checked while reading
        json_type = {"Content-Type": "application/json"}
        r = httpx.put(f"{url}/api/map", content=chunks, headers=json_type, timeout=10)
        assert r.status_code == 413
        assert httpx.get(f"{url}/api/maps", timeout=10).json() == []
        assert httpx.put(f"{url}/api/map", json=MAP, timeout=10).status_code == 200


def test_cors_is_closed_unless_an_origin_is_configured(tmp_path):
    preflight = {"Access-Control-Request-Method": "PUT"}
    with topside_process(tmp_path / "closed", "--no-zenoh") as url:
        r = httpx.options(
            f"{url}/api/map", headers={"Origin": "http://evil.example", **preflight}, timeout=10
        )
        assert "access-control-allow-origin" not in r.headers
        r = httpx.get(f"{url}/api/status", headers={"Origin": "http://evil.example"}, timeout=10)
        assert "access-control-allow-origin" not in r.headers
    with topside_process(
        tmp_path / "open", "--no-zenoh", "--cors-origin", "http://ok.example"
    ) as url:
        r = httpx.options(
            f"{url}/api/map", headers={"Origin": "http://ok.example", **preflight}, timeout=10
        )
        assert r.headers.get("access-control-allow-origin") == "http://ok.example"
        r = httpx.options(
            f"{url}/api/map", headers={"Origin": "http://evil.example", **preflight}, timeout=10
        )
        assert r.headers.get("access-control-allow-origin") != "http://evil.example"
