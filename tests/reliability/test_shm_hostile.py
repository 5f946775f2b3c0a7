"""Shared memory against a hostile or careless client: foreign keys and owners, truncation, unregister in flight.

The reference for "nothing was touched" is the process's own /proc view (no descriptor, no mapping of the
object) and the registry's status; the reference for the answers is the torch model.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.errors import ApiError
from service.shm import Lease, Registry
from service.shm_region import SHM_DIR
from tests.helpers.engine import held_engine
from tests.helpers.reference import torch_reference
from tests.helpers.shm import REGISTER, V2_TYPES, unique
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import outputs_of, post

FOREIGN_UID = 12345


def make_object(name: str, size: int, fill: bytes = b"\0") -> Path:
    """A POSIX shared-memory object of `size` bytes, created and closed (this process keeps no handle on it)."""
    path = SHM_DIR / name
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, (fill * size)[:size])
    finally:
        os.close(fd)
    return path


@pytest.fixture
def objects() -> Iterator[list[Path]]:
    """Objects a test makes, removed afterwards."""
    made: list[Path] = []
    yield made
    for path in made:
        path.unlink(missing_ok=True)


def held(path: Path) -> bool:
    """Whether this process has the object open or mapped (the server under test runs in it)."""
    fds = Path("/proc/self/fd")
    opened = any(os.path.realpath(fds / fd) == str(path) for fd in os.listdir(fds) if (fds / fd).is_symlink())
    return opened or str(path) in Path("/proc/self/maps").read_text()


def register(client: TestClient, name: str, path: Path, **extra: object):
    return client.post(REGISTER.format(name), json={"key": "/" + path.name, "byte_size": path.stat().st_size} | extra)


@pytest.fixture(scope="module")
def app_client(tiny):
    with TestClient(create_app(make_settings(tiny, shared_memory=True, models=["wote"]))) as c:
        yield c


def in_background(client: TestClient, path: str, body: dict) -> tuple[threading.Thread, dict]:
    answer: dict = {}
    worker = threading.Thread(target=lambda: answer.setdefault("r", client.post(path, json=body)))
    worker.start()
    return worker, answer


def v2_with_output_region(inputs: dict[str, np.ndarray], region: str, size: int) -> dict:
    """A V2 JSON request: inputs inline, cost_map placed in `region`, best_anchor in the reply."""
    placed = {"shared_memory_region": region, "shared_memory_byte_size": size}
    return {
        "inputs": [
            {"name": n, "datatype": V2_TYPES[a.dtype.name], "shape": list(a.shape), "data": a.reshape(-1).tolist()}
            for n, a in inputs.items()
        ],
        "outputs": [{"name": "cost_map", "parameters": placed}, {"name": "best_anchor"}],
    }


def reference_cost_map(tiny, inputs: dict[str, np.ndarray]) -> np.ndarray:
    batch = inputs["bev"].shape[0]
    return torch_reference(tiny.models["wote"], "learned", dict(inputs, lam=np.ones(batch, np.float32)))["cost_map"]


def test_a_key_outside_the_prefix_and_a_missing_one_get_one_403_and_nothing_is_opened(app_client, objects):
    foreign = make_object(unique("x").replace("plans_", "other_"), 4096)
    objects.append(foreign)
    missing_key = "/" + unique("none")
    refused = register(app_client, "foreign", foreign)
    missing = app_client.post(REGISTER.format("missing"), json={"key": missing_key, "byte_size": 4096})
    assert refused.status_code == missing.status_code == 403
    keys = ((refused, "/" + foreign.name), (missing, missing_key))
    untold = [r.json()["error"].replace(repr(k), "KEY") for r, k in keys]
    assert untold[0] == untold[1]  # one message whether the object exists or not
    assert "4096" not in refused.text and not held(foreign)
    assert app_client.get("/v2/systemsharedmemory/status").json() == []


def test_an_object_of_another_user_is_403_unless_its_uid_is_allowed(tiny, app_client, objects):
    path = make_object(unique("uid"), 4096)
    objects.append(path)
    os.chown(path, FOREIGN_UID, FOREIGN_UID)
    r = register(app_client, "other-user", path)
    assert r.status_code == 403 and r.json()["error"].startswith("key:") and not held(path)
    link = SHM_DIR / unique("link")  # a symlink under the prefix to an object of ours: refused the same way
    own = make_object(unique("own"), 64)
    objects.extend([link, own])
    link.symlink_to(own)
    assert register(app_client, "link", link).status_code == 403
    allowed = make_settings(tiny, shared_memory=True, models=["wote"], shm_allowed_uids=[FOREIGN_UID])
    with TestClient(create_app(allowed)) as c:
        assert register(c, "other-user", path).status_code == 200


def test_an_output_region_truncated_mid_request_is_a_400_and_the_server_keeps_serving(
    app_client, tiny, objects, monkeypatch
):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=61)
    out = make_object(unique("out"), 1 << 16)
    objects.append(out)
    assert register(app_client, "trunc-out", out).status_code == 200
    try:
        with held_engine(monkeypatch) as (entered, release):
            body = v2_with_output_region(inputs, "trunc-out", 1 << 16)
            worker, answer = in_background(app_client, "/v2/models/wote/infer", body)
            assert entered.wait(timeout=20)
            os.truncate(out, 1024)  # the owner shrinks it while the request is in the engine
            release.set()
            worker.join(timeout=30)
        r = answer["r"]
        assert r.status_code == 400 and "truncated" in r.json()["error"], r.text
        assert r.json()["error"].startswith("outputs.cost_map.parameters.shared_memory_region:")
    finally:
        app_client.post("/v2/systemsharedmemory/region/trunc-out/unregister")
    want = torch_reference(tiny.models["wote"], "learned", dict(inputs, lam=np.ones(1, np.float32)))
    got = outputs_of(post(app_client, "wote", inputs))
    np.testing.assert_allclose(got["fused_scores"], want["fused_scores"], atol=1e-4)


def test_an_input_region_truncated_after_registering_is_a_400(app_client, tiny, objects):
    bev = make_inputs(tiny.configs["wote"], batch=1, seed=62)["bev"]
    path = make_object(unique("in"), bev.nbytes)
    objects.append(path)
    assert register(app_client, "trunc-in", path).status_code == 200
    try:
        os.truncate(path, bev.nbytes // 2)
        body = {
            "inputs": [
                {
                    "name": "bev",
                    "datatype": "FP32",
                    "shape": list(bev.shape),
                    "parameters": {"shared_memory_region": "trunc-in", "shared_memory_byte_size": bev.nbytes},
                }
            ]
        }
        r = app_client.post("/v2/models/wote/infer", json=body)
        assert r.status_code == 400 and "truncated" in r.json()["error"], r.text
    finally:
        app_client.post("/v2/systemsharedmemory/region/trunc-in/unregister")


def test_unregister_in_flight_is_409_for_an_output_and_the_write_is_not_redirected(
    app_client, tiny, objects, monkeypatch
):
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=63)
    first, second = make_object(unique("a"), 1 << 16), make_object(unique("b"), 1 << 16)
    objects.extend([first, second])
    assert register(app_client, "out", first).status_code == 200
    with held_engine(monkeypatch) as (entered, release):
        body = v2_with_output_region(inputs, "out", 1 << 16)
        worker, answer = in_background(app_client, "/v2/models/wote/infer", body)
        assert entered.wait(timeout=20)
        busy = app_client.post("/v2/systemsharedmemory/region/out/unregister")
        everything = app_client.post("/v2/systemsharedmemory/unregister")
        again = register(app_client, "out", second)  # the name is still taken: no redirect possible
        release.set()
        worker.join(timeout=30)
    assert busy.status_code == everything.status_code == 409 and "in use" in busy.json()["error"]
    assert again.status_code == 400
    assert answer["r"].status_code == 200, answer["r"].text
    want = reference_cost_map(tiny, inputs)
    placed = np.frombuffer(first.read_bytes(), np.float32, want.size).reshape(want.shape)
    np.testing.assert_allclose(placed, want, atol=1e-5)
    assert not any(second.read_bytes())
    assert app_client.post("/v2/systemsharedmemory/region/out/unregister").status_code == 200


def test_two_registries_on_one_directory_see_each_others_regions_and_leases(tmp_path, objects):
    """Two workers' registries: registered through one, read through the other; a lease in one is a 409 in the other."""
    one, two = Registry(directory=tmp_path), Registry(directory=tmp_path)
    first, second = make_object(unique("w1"), 64, b"\x01"), make_object(unique("w2"), 64, b"\x02")
    objects.extend([first, second])
    try:
        one.register("r", {"key": "/" + first.name, "byte_size": 64})
        with Lease(two) as lease:
            assert bytes(lease.read("f", "r", 8, 4)) == b"\x01" * 4
            with pytest.raises(ApiError) as busy:
                one.unregister("r")
            assert busy.value.status == 409
        one.unregister("r")
        with pytest.raises(ApiError) as gone, Lease(two) as lease:
            lease.read("f", "r", 0, 4)
        assert gone.value.status == 400
        two.register("r", {"key": "/" + second.name, "byte_size": 64})  # the name again, another object
        with Lease(one) as lease:
            assert bytes(lease.read("f", "r", 0, 4)) == b"\x02" * 4
        assert [s["key"] for s in one.status(None)] == ["/" + second.name]
    finally:
        one.close()
        two.close()
