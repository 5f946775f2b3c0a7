"""`plans-serve --workers 2`: register -> unregister cycles leave every worker's descriptor count flat.

A region registered through one worker and unregistered through the other stays open in the first (the object's
descriptor and its lock file's) until that worker next reads the shared table; registering the same name there
again used to overwrite that stale copy without closing it, two descriptors leaked per cycle. The reference is
each worker's own /proc/PID/fd, counted after a warm-up and again after the cycles."""

from __future__ import annotations

import http.client
import os
import time

import psutil
import pytest

from bench import server as bench_server
from service.shm_region import SHM_DIR
from tests.helpers.shm import WORKERS_SHM_ENV, unique

WORKERS = 2
ENV = WORKERS_SHM_ENV
WARM_UP = 20
SLACK = 6  # descriptors a worker may hold beyond its warm count: a connection still closing, the last stale region


def post(port: int, path: str, body: str = "") -> int:
    """A POST on a connection of its own, so that the kernel spreads the cycles over both workers."""
    conn = http.client.HTTPConnection(bench_server.HOST, port, timeout=30)
    try:
        conn.request("POST", path, body=body, headers={"Content-Type": "application/json", "Connection": "close"})
        response = conn.getresponse()
        response.read()
        return response.status
    finally:
        conn.close()


def cycle(port: int, name: str) -> None:
    """One client's cycle: a fresh object, registered under the same region name, unregistered, unlinked."""
    key = unique("fd")
    fd = os.open(SHM_DIR / key, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.ftruncate(fd, 4096)
        body = f'{{"key": "/{key}", "byte_size": 4096}}'
        assert post(port, f"/v2/systemsharedmemory/region/{name}/register", body) == 200
        assert post(port, f"/v2/systemsharedmemory/region/{name}/unregister") == 200
    finally:
        os.close(fd)
        (SHM_DIR / key).unlink()


def descriptors(pids: list[int]) -> list[int]:
    return [len(os.listdir(f"/proc/{pid}/fd")) for pid in pids]


def worker_pids(srv: bench_server.Server) -> list[int]:
    """The supervisor's children once both listen on the port."""
    deadline = time.monotonic() + 120
    while True:
        children = psutil.Process(srv.proc.pid).children()
        listening = [
            p.pid
            for p in children
            if any(c.status == psutil.CONN_LISTEN and c.laddr.port == srv.port for c in p.net_connections("tcp"))
        ]
        if len(listening) == WORKERS:
            return sorted(listening)
        assert time.monotonic() < deadline, srv.log.read_text()[-2000:]
        time.sleep(0.2)


def check_flat(tiny, tmp_path, cycles: int) -> None:
    with bench_server.service(tiny.model_dir, ["wote"], tmp_path / "serve.log", ENV, workers=WORKERS) as srv:
        pids = worker_pids(srv)
        for _ in range(WARM_UP):
            cycle(srv.port, "reused")
        warm = descriptors(pids)
        for _ in range(cycles):
            cycle(srv.port, "reused")
        time.sleep(0.5)  # the last connections' sockets closed
        after = descriptors(pids)
    grown = [a - w for a, w in zip(after, warm, strict=True)]
    print(f"{cycles} cycles: descriptors per worker {warm} -> {after}")  # the figure, with -s
    assert all(g <= SLACK for g in grown), f"descriptors per worker {warm} -> {after} over {cycles} cycles"


def test_register_unregister_cycles_across_two_workers_leak_no_descriptor(tiny, tmp_path):
    check_flat(tiny, tmp_path, 300)  # the leak was 2 a cycle on a worker: about 300 here


@pytest.mark.slow
def test_ten_thousand_cycles_across_two_workers_leak_no_descriptor(tiny, tmp_path):
    check_flat(tiny, tmp_path, 10_000)
