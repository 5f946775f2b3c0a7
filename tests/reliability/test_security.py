"""Security properties (SECURITY.md): who may call what, limits before work, no pickle, no request reaching the disk.

Covered elsewhere and not repeated: 401 for a missing, wrong or scheme-less token on predict and V2 infer, 413
for a declared Content-Length over max_body_bytes, 422 past max_anchors (tests/service/test_bad_input.py); a
declared tensor size refused from its header without allocating (tests/reliability/test_decoder_fuzz.py).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient

from service import auth as service_auth
from service import codec
from service.app import create_app
from tests.helpers.tiny import ROOT, make_settings
from tests.helpers.wire import TOKEN, auth, mp

PUBLIC = {  # routes that answer without the token: health, server metadata and operations
    "GET /v2",
    "GET /v2/health/live",
    "GET /v2/health/ready",
    "GET /v2/models/{model}/ready",
    "GET /v2/models/{model}/versions/{version}/ready",
    "GET /metrics",
    "GET /v1/stats",
    "GET /v1/models",
}
CODE_DIRS = ("model", "export", "service", "bench", "deploy", "tests")
PICKLING = {"pickle", "_pickle", "cPickle", "cloudpickle", "dill", "joblib", "shelve", "marshal"}


@pytest.fixture(scope="module")
def locked(tiny):
    """An app with a token and a 64 KiB body limit."""
    with TestClient(create_app(make_settings(tiny, api_token=TOKEN, max_body_bytes=64 << 10))) as c:
        yield c


def routes(client: TestClient) -> list[tuple[str, str]]:
    """(method, path template) of every route in the app's own OpenAPI schema."""
    return [(m.upper(), p) for p, ops in client.app.openapi()["paths"].items() for m in ops]


def test_every_route_but_the_public_ones_needs_the_token(locked):
    guarded = []
    for method, path in routes(locked):
        url = path.replace("{model}", "wote").replace("{name}", "r").replace("{version}", "1")
        r = locked.request(method, url, content=b"{}", headers={"Content-Type": "application/json"})
        if f"{method} {path}" in PUBLIC:
            assert r.status_code != 401, (method, path)
        else:
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", (method, path, r.status_code)
            guarded.append(path)
    assert "/v1/models/{model}/predict" in guarded and "/v2/models/{model}/infer" in guarded
    assert "/v2/models/{model}/versions/{version}/infer" in guarded


def test_token_is_compared_in_constant_time(locked, monkeypatch):
    calls = []
    real = service_auth.hmac.compare_digest

    def recording(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(service_auth.hmac, "compare_digest", recording)
    assert locked.post("/v1/models/wote/predict", content=mp(), headers=auth("x" * len(TOKEN))).status_code == 401
    assert locked.post("/v1/models/wote/predict", content=mp(), headers=auth()).status_code == 200
    assert calls == [(b"x" * len(TOKEN), TOKEN.encode()), (TOKEN.encode(), TOKEN.encode())]


def test_chunked_body_over_the_limit_is_413_and_never_decoded(locked, monkeypatch):
    decoded = []
    monkeypatch.setattr(codec, "load_body", lambda *a: decoded.append(a))

    def chunks():  # no Content-Length: the limit must hold while streaming
        for _ in range(80):
            yield b"\0" * 1024

    r = locked.post("/v1/models/wote/predict", content=chunks(), headers=auth())
    assert r.status_code == 413 and "max_body_bytes" in r.json()["error"] and decoded == []


def test_no_pickle_in_any_code_path():
    """No module of the repo imports a pickling library, calls torch.load, or loads numpy with allow_pickle=True."""
    found = []
    for path in sorted(p for d in CODE_DIRS for p in (ROOT / d).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            found += [f"{path}: import {n}" for n in names if n.split(".")[0] in PICKLING]
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                if node.func.attr == "load" and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch":
                    found.append(f"{path}:{node.lineno}: torch.load")
                if any(
                    k.arg == "allow_pickle" and not (isinstance(k.value, ast.Constant) and k.value.value is False)
                    for k in node.keywords
                ):
                    found.append(f"{path}:{node.lineno}: allow_pickle not False")
    tracked = subprocess.run(
        ["git", "ls-files", "*.pkl", "*.pickle", "*.pt", "*.pth", "*.ckpt", "*.joblib"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    ).stdout.split()
    assert found == [] and tracked == []


@pytest.mark.parametrize("shared_memory", [False, True], ids=["default", "shared-memory-on"])
def test_no_request_reaches_the_filesystem(tiny, shared_memory):
    """With an audit hook on: hostile paths, names and bodies on every route open no file (once warm)."""
    hostile = [
        "..%2F..%2Fetc%2Fpasswd",
        quote("/etc/passwd", safe=""),
        "wote%00",
        "..",
        "~root",
        quote(str(tiny.model_dir / "wote" / "style"), safe=""),
    ]
    bodies = [
        mp(),
        b'{"inputs": {"../../etc/passwd": [[1]]}}',
        b'{"key": "../../etc/passwd", "byte_size": 8}',
        b'{"key": "/dev/shm/../../etc/passwd", "byte_size": 8}',
    ]
    with TestClient(create_app(make_settings(tiny, shared_memory=shared_memory))) as client:

        def send_all() -> None:
            for method, path in routes(client):
                for name in hostile:
                    url = path.replace("{model}", name).replace("{name}", name)
                    for body in bodies:
                        client.request(method, url, content=body, headers={"Content-Type": "application/json"})

        send_all()  # warm: lazy imports and caches open their files now
        opened = []
        audit.target = opened
        try:
            send_all()
        finally:
            audit.target = None
    assert opened == []


class _Audit:
    """One process-wide audit hook (hooks cannot be removed), recording file events while `target` is a list."""

    EVENTS = ("open", "os.listdir", "os.scandir", "os.remove", "os.rename", "shutil.rmtree", "os.mkdir", "os.chmod")

    def __init__(self) -> None:
        self.target: list | None = None
        sys.addaudithook(self)

    def __call__(self, event: str, args: tuple) -> None:
        if self.target is not None and event in self.EVENTS and not (event == "open" and isinstance(args[0], int)):
            self.target.append((event, args[0]))


audit = _Audit()
