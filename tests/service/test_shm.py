"""System shared memory: tritonclient regions and v1 `shm` inputs give the wire's answers; each misuse is a 4xx."""

from __future__ import annotations

import os
import threading
from multiprocessing import shared_memory

import msgpack
import numpy as np
import pytest
import tritonclient.http as triton
import tritonclient.utils.shared_memory as triton_shm
from fastapi.testclient import TestClient

from service import codec
from service.app import create_app
from service.client import Client, PredictError
from service.shm_region import SHM_DIR
from tests.helpers.engine import held_engine
from tests.helpers.net import serve
from tests.helpers.reference import torch_reference
from tests.helpers.shm import REGISTER, V2_TYPES, put, unique
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import outputs_of, post

TOKEN = "shm-token-for-the-tests"
SHM_TOKEN = "a-shared-memory-only-token"


@pytest.fixture(scope="module")
def shm_url(tiny):
    with serve(make_settings(tiny, shared_memory=True)) as url:
        yield url


@pytest.fixture(scope="module")
def app_client(tiny):
    """In process, shared memory on."""
    with TestClient(create_app(make_settings(tiny, shared_memory=True))) as c:
        yield c


@pytest.fixture
def segment():
    """A fresh POSIX shared-memory object of 1 MiB (removed afterwards)."""
    memory = shared_memory.SharedMemory(unique("seg"), create=True, size=1 << 20)
    yield memory
    memory.close()
    memory.unlink()


def shm_post(client: TestClient, model: str, refs: dict, parameters: dict | None = None, route: str = "predict"):
    body = msgpack.packb({"inputs": refs, "parameters": parameters or {}}, use_bin_type=True)
    return client.post(f"/v1/models/{model}/{route}", content=body, headers={"Content-Type": codec.MSGPACK})


def register(client: TestClient, memory: shared_memory.SharedMemory, name: str | None = None, **body):
    body = {"key": "/" + memory.name, "offset": 0, "byte_size": memory.size} | body
    return client.post(REGISTER.format(name or memory.name), json=body)


def test_tritonclient_region_gives_the_binary_http_answer_in_and_out(shm_url, tiny):
    inputs = make_inputs(tiny.configs["wote"], batch=2, seed=40)
    names = ("fused_scores", "best_anchor", "cost_map")
    client = triton.InferenceServerClient(shm_url.removeprefix("http://"))
    assert "system_shared_memory" in client.get_server_metadata()["extensions"]
    binary = []
    for n, a in inputs.items():
        binary.append(triton.InferInput(n, list(a.shape), V2_TYPES[a.dtype.name]))
        binary[-1].set_data_from_numpy(a, binary_data=True)
    want = client.infer(
        "wote", binary, outputs=[triton.InferRequestedOutput(n) for n in names], parameters={"cost_source": "residual"}
    )
    in_size, out_size = sum(a.nbytes for a in inputs.values()), 1 << 16
    key_in, key_out = "/" + unique("in"), "/" + unique("out")
    h_in = triton_shm.create_shared_memory_region("in", key_in, in_size)
    h_out = triton_shm.create_shared_memory_region("out", key_out, out_size)
    try:
        triton_shm.set_shared_memory_region(h_in, list(inputs.values()))
        client.register_system_shared_memory("in", key_in, in_size)
        client.register_system_shared_memory("out", key_out, out_size)
        assert {r["name"]: r["byte_size"] for r in client.get_system_shared_memory_status()} == {
            "in": in_size,
            "out": out_size,
        }
        placed, offset = [], 0
        for n, a in inputs.items():
            placed.append(triton.InferInput(n, list(a.shape), V2_TYPES[a.dtype.name]))
            placed[-1].set_shared_memory("in", a.nbytes, offset)
            offset += a.nbytes
        requested = [triton.InferRequestedOutput(n) for n in names]
        requested[2].set_shared_memory("out", out_size, 0)  # cost_map into the output region, the rest as binary
        got = client.infer("wote", placed, outputs=requested, parameters={"cost_source": "residual"})
        cost = got.get_output("cost_map")
        assert cost["parameters"]["shared_memory_region"] == "out"
        cost_map = triton_shm.get_contents_as_numpy(h_out, np.float32, cost["shape"])
        np.testing.assert_array_equal(cost_map, want.as_numpy("cost_map"))
        for n in ("fused_scores", "best_anchor"):
            np.testing.assert_array_equal(got.as_numpy(n), want.as_numpy(n))
        reference = torch_reference(tiny.models["wote"], "residual", dict(inputs, lam=np.ones(2, np.float32)))
        np.testing.assert_allclose(cost_map, reference["cost_map"], atol=1e-5)
        client.unregister_system_shared_memory("in")
        assert [r["name"] for r in client.get_system_shared_memory_status()] == ["out"]
        client.unregister_system_shared_memory()
        assert client.get_system_shared_memory_status() == []
    finally:
        client.unregister_system_shared_memory()
        for h in (h_in, h_out):
            triton_shm.destroy_shared_memory_region(h)
        client.close()


def test_v1_shm_inputs_give_the_inline_answer_with_the_client_helper(shm_url, tiny):
    inputs = make_inputs(tiny.configs["resworld"], batch=2, seed=41, history=True)
    with Client(shm_url) as client:
        inline = client.predict("resworld", **inputs)
        with client.shared_memory("v1-inputs", 1 << 20) as region:
            placed = client.predict("resworld", **region.place(**inputs))
            half = client.predict("resworld", **region.place(**dict(inputs, bev=inputs["bev"].astype(np.float16))))
            inline_half = client.predict("resworld", **dict(inputs, bev=inputs["bev"].astype(np.float16)))
    assert placed.keys() == inline.keys()
    for n in inline:
        np.testing.assert_array_equal(placed[n], inline[n])
        np.testing.assert_array_equal(half[n], inline_half[n])


def test_v1_shm_inputs_at_an_offset_in_process(app_client, tiny, segment):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=42)
    assert register(app_client, segment).status_code == 200
    try:
        refs = put(segment, inputs, offset=4096 + 8)
        got = outputs_of(shm_post(app_client, "wote", refs))
        want = outputs_of(post(app_client, "wote", inputs))
        for n in want:
            np.testing.assert_array_equal(got[n], want[n])
        png = shm_post(app_client, "wote", refs, route="render")
        assert png.status_code == 200 and png.content == post(app_client, "wote", inputs, route="render").content
    finally:
        app_client.post(f"/v2/systemsharedmemory/region/{segment.name}/unregister")


def test_unregistering_a_region_in_use_is_409_and_the_request_finishes(app_client, tiny, segment, monkeypatch):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=43)
    assert register(app_client, segment).status_code == 200
    refs, answer = put(segment, inputs), {}
    with held_engine(monkeypatch) as (entered, release):
        worker = threading.Thread(target=lambda: answer.setdefault("r", shm_post(app_client, "wote", refs)))
        worker.start()
        assert entered.wait(timeout=20)  # parsed, its region leased, in the engine
        region = app_client.app.state.runtime.shm.regions[segment.name]
        assert region.leases == 1
        busy = app_client.post(f"/v2/systemsharedmemory/region/{segment.name}/unregister")
        everything = app_client.post("/v2/systemsharedmemory/unregister")
        release.set()
        worker.join(timeout=30)
    assert busy.status_code == 409 and "in use" in busy.json()["error"]
    assert everything.status_code == 409
    got = outputs_of(answer["r"])
    want = torch_reference(tiny.models["wote"], "learned", dict(inputs, lam=np.ones(1, np.float32)))
    np.testing.assert_allclose(got["fused_scores"], want["fused_scores"], atol=1e-4)
    assert region.leases == 0
    assert app_client.post(f"/v2/systemsharedmemory/region/{segment.name}/unregister").status_code == 200
    assert shm_post(app_client, "wote", refs).status_code == 400  # gone now


def v2_body(name: str, arr: np.ndarray, region: str, offset: int, size: int) -> dict:
    return {
        "inputs": [
            {
                "name": name,
                "datatype": V2_TYPES[arr.dtype.name],
                "shape": list(arr.shape),
                "parameters": {
                    "shared_memory_region": region,
                    "shared_memory_offset": offset,
                    "shared_memory_byte_size": size,
                },
            }
        ]
    }


def test_each_misuse_is_a_4xx_naming_the_field_and_the_server_keeps_serving(app_client, tiny, segment, tmp_path):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=44)
    bev = inputs["bev"]
    outside = tmp_path / "secret"
    outside.write_bytes(b"x" * 4096)
    link = SHM_DIR / unique("link")
    link.symlink_to(outside)
    small = shared_memory.SharedMemory(unique("small"), create=True, size=4096)
    try:
        assert register(app_client, segment).status_code == 200
        assert register(app_client, small).status_code == 200
        refs = put(segment, inputs)
        cases = [
            (
                "register a key with a path",
                REGISTER.format("x"),
                {"key": "/../etc/passwd", "byte_size": 8},
                400,
                "key:",
            ),
            ("register a nested key", REGISTER.format("x"), {"key": "/a/b", "byte_size": 8}, 400, "key:"),
            ("register an absolute path", REGISTER.format("x"), {"key": str(outside), "byte_size": 8}, 400, "key:"),
            (
                "register a symlink out of /dev/shm",
                REGISTER.format("x"),
                {"key": "/" + link.name, "byte_size": 8},
                403,
                "key:",
            ),
            (
                "register a missing key",
                REGISTER.format("x"),
                {"key": "/" + unique("none"), "byte_size": 8},
                403,
                "key:",
            ),
            ("register outside the prefix", REGISTER.format("x"), {"key": "/other", "byte_size": 8}, 403, "key:"),
            (
                "register past the object",
                REGISTER.format("x"),
                {"key": "/" + segment.name, "offset": 8, "byte_size": segment.size},
                400,
                "byte_size:",
            ),
            (
                "register a taken name",
                REGISTER.format(segment.name),
                {"key": "/" + segment.name, "byte_size": 8},
                400,
                "name:",
            ),
            (
                "register a negative offset",
                REGISTER.format("x"),
                {"key": "/" + segment.name, "offset": -1, "byte_size": 8},
                400,
                "offset:",
            ),
        ]
        for what, path, body, status, field in cases:
            r = app_client.post(path, json=body)
            assert (r.status_code, r.json()["error"].split(" ")[0]) == (status, field), (what, r.text)
        v1_cases = [
            ("unregistered region", dict(refs, bev=dict(refs["bev"], shm="nobody")), "inputs.bev.shm:"),
            ("offset out of range", dict(refs, bev=dict(refs["bev"], offset=segment.size - 8)), "inputs.bev.shm:"),
            ("negative offset", dict(refs, bev=dict(refs["bev"], offset=-4)), "inputs.bev.offset:"),
            ("past a small region", dict(refs, bev=dict(refs["bev"], shm=small.name)), "inputs.bev.shm:"),
            ("data and shm", dict(refs, bev=dict(refs["bev"], data=b"")), "inputs.bev:"),
        ]
        for what, body, field in v1_cases:
            r = shm_post(app_client, "wote", body)
            assert (r.status_code, r.json()["error"].split(" ")[0]) == (400, field), (what, r.text)
        v2_cases = [
            (
                "size mismatch",
                v2_body("bev", bev, segment.name, 0, bev.nbytes - 4),
                "inputs.bev.parameters.shared_memory_byte_size:",
            ),
            (
                "unregistered region",
                v2_body("bev", bev, "nobody", 0, bev.nbytes),
                "inputs.bev.parameters.shared_memory_region:",
            ),
            (
                "offset out of range",
                v2_body("bev", bev, segment.name, segment.size, bev.nbytes),
                "inputs.bev.parameters.shared_memory_region:",
            ),
            (
                "negative offset",
                v2_body("bev", bev, segment.name, -1, bev.nbytes),
                "inputs.bev.parameters.shared_memory_offset:",
            ),
        ]
        for what, body, field in v2_cases:
            r = app_client.post("/v2/models/wote/infer", json=body)
            assert (r.status_code, r.json()["error"].split(" ")[0]) == (400, field), (what, r.text)
        too_small = {
            "inputs": [
                {"name": n, "datatype": V2_TYPES[a.dtype.name], "shape": list(a.shape), "data": a.reshape(-1).tolist()}
                for n, a in inputs.items()
            ],
            "outputs": [
                {
                    "name": "cost_map",
                    "parameters": {"shared_memory_region": small.name, "shared_memory_byte_size": 1024},
                }
            ],
        }
        r = app_client.post("/v2/models/wote/infer", json=too_small)
        assert r.status_code == 400 and r.json()["error"].startswith(
            "outputs.cost_map.parameters.shared_memory_byte_size:"
        ), r.text
        os.ftruncate(small._fd, 1024)  # the owner shrinks the object under a registered region: a 400, not a fault
        ego = {"shm": small.name, "offset": 2048, "dtype": "float32", "shape": [1, 3]}  # in the region, past the object
        r = shm_post(app_client, "wote", dict(refs, ego=ego))
        assert r.status_code == 400 and "truncated" in r.json()["error"], r.text
        assert app_client.get("/v2/systemsharedmemory/region/nobody/status").status_code == 404
        got = outputs_of(shm_post(app_client, "wote", refs))  # still serving, from the same region
        np.testing.assert_array_equal(got["best_anchor"], outputs_of(post(app_client, "wote", inputs))["best_anchor"])
    finally:
        app_client.post("/v2/systemsharedmemory/unregister")
        link.unlink()
        small.close()
        small.unlink()


def test_disabled_by_default_and_behind_the_token(tiny, client, segment):
    r = register(client, segment)
    assert r.status_code == 400 and "PLANS_SHARED_MEMORY" in r.json()["error"]
    r = shm_post(client, "wote", {"bev": {"shm": "x", "dtype": "float32", "shape": [1]}})
    assert r.status_code == 400 and r.json()["error"].startswith("inputs.bev.shm:")
    with TestClient(create_app(make_settings(tiny, shared_memory=True, api_token=TOKEN, models=["wote"]))) as c:
        assert register(c, segment).status_code == 401
        assert c.get("/v2/systemsharedmemory/status").status_code == 401
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert (
            c.post(REGISTER.format("t"), json={"key": "/" + segment.name, "byte_size": 64}, headers=auth).status_code
            == 200
        )
        assert c.get("/v2/systemsharedmemory/status", headers=auth).json() == [
            {"name": "t", "key": "/" + segment.name, "offset": 0, "byte_size": 64}
        ]


def test_the_shm_token_guards_the_shared_memory_routes_only(tiny, segment):
    with TestClient(create_app(make_settings(tiny, shared_memory=True, shm_token=SHM_TOKEN, models=["wote"]))) as c:
        refused = register(c, segment)
        assert refused.status_code == 401 and refused.json()["error"].startswith("Plans-Shm-Token:")
        assert SHM_TOKEN not in refused.text
        body = {"key": "/" + segment.name, "byte_size": 64}
        assert c.post(REGISTER.format("t"), json=body, headers={"Plans-Shm-Token": SHM_TOKEN[:-1]}).status_code == 401
        assert c.post(REGISTER.format("t"), json=body, headers={"Plans-Shm-Token": SHM_TOKEN}).status_code == 200
        assert post(c, "wote", make_inputs(tiny.configs["wote"], batch=1, seed=45)).status_code == 200


def test_client_helper_refuses_arrays_that_do_not_fit(shm_url):
    with Client(shm_url) as client, client.shared_memory("tiny", 64) as region:
        with pytest.raises(ValueError, match="do not fit"):
            region.place(x=np.zeros(32, np.float32))
    with Client(shm_url) as client:
        with pytest.raises(PredictError) as refused:
            client.predict("wote", bev={"shm": "gone", "dtype": "float32", "shape": [1, 8, 16, 16]})
    assert refused.value.status == 400
