"""System shared memory (Triton's V2 extension): regions a colocated client registers by POSIX key.

One region (the registration policy, the bytes through its descriptor) is service/shm_region.py; this module
is the registry. Leases: a request holds every region it names, inputs and outputs, from its parsing until its
outputs are placed; unregistering a held region is 409.

Across worker processes: the table of regions is a JSON file in a private directory (plans-serve's run
directory, else a temp directory of this process), rewritten atomically under an exclusive flock, with a
generation counter beside it that every worker maps and reads per lookup. A worker opens a region lazily the
first time a request names it, and drops it once the table no longer has it. A lease is a shared flock on the
region's lock file, held by each worker that uses the region; unregister takes it exclusively, without waiting,
or answers 409. No FastAPI here.
"""

from __future__ import annotations

import fcntl
import json
import mmap
import os
import re
import secrets
import shutil
import struct
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from service.errors import ApiError, bad_request
from service.shm_region import Policy, Region, count

NAME = re.compile(r"[A-Za-z0-9_.:-]{1,128}")
MAX_REGIONS = 256
DISABLED = "shared memory is not enabled on this server (PLANS_SHARED_MEMORY=true turns it on)"
GENERATION = struct.Struct("<Q")
STATUS_FIELDS = ("name", "key", "offset", "byte_size")
REGISTER_FIELDS = ("key", "offset", "byte_size", "read_only")  # anything else in a register body is a 400


class Registry:
    """The regions of a server (every worker of it) by name, and those this worker has open."""

    def __init__(
        self,
        policy: Policy | None = None,
        directory: Path | None = None,
        max_read_bytes: int = 64 << 20,
        offload_bytes: int = 1 << 20,
    ) -> None:
        self.policy = policy or Policy()
        self.max_read_bytes = max_read_bytes  # what one request may read from regions, all its inputs together
        self.offload_bytes = offload_bytes  # a read this large is never done on the event loop (ReadOffLoop)
        self.own_dir = directory is None
        self.dir = Path(tempfile.mkdtemp(prefix="plans-shm-")) if directory is None else directory
        self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.table_path, self.lock_path = self.dir / "regions.json", self.dir / "regions.lock"
        gen_fd = os.open(self.dir / "generation", os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            if os.fstat(gen_fd).st_size < GENERATION.size:  # never shrunk afterwards: the mapping cannot fault
                os.ftruncate(gen_fd, GENERATION.size)
            self.generation = mmap.mmap(gen_fd, GENERATION.size)
        finally:
            os.close(gen_fd)
        self.regions: dict[str, Region] = {}  # open in this worker
        self.entries: dict[str, dict[str, Any]] = {}  # the table as last read
        self.seen = -1  # the generation `entries` was read at
        self.mutex = threading.RLock()  # a request may be decoded off the event loop

    @classmethod
    def from_settings(cls, settings: Any) -> Registry:
        policy = Policy(settings.shm_key_prefix, frozenset(settings.shm_allowed_uids))
        directory = settings.run_dir / "shm" if settings.run_dir is not None else None
        limit = settings.max_shm_read_bytes or settings.max_body_bytes
        return cls(policy, directory, limit, settings.decode_offload_bytes)

    # -- the table that the workers share ------------------------------------------------------------
    @contextmanager
    def _locked(self) -> Iterator[dict[str, dict[str, Any]]]:
        """The table read fresh under the exclusive lock; written back, and the generation bumped, if changed."""
        with open(self.lock_path, "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            entries = self._read()
            before = json.dumps(entries, sort_keys=True)
            yield entries
            if json.dumps(entries, sort_keys=True) != before:
                tmp = self.dir / f"regions.{secrets.token_hex(4)}.tmp"
                tmp.write_text(json.dumps(entries))
                os.replace(tmp, self.table_path)
                GENERATION.pack_into(self.generation, 0, GENERATION.unpack_from(self.generation)[0] + 1)

    def _read(self) -> dict[str, dict[str, Any]]:
        try:
            return json.loads(self.table_path.read_text())
        except FileNotFoundError:
            return {}

    def _sync(self) -> None:
        """Re-read the table when a request of any worker changed it; retire the regions it no longer has."""
        generation = GENERATION.unpack_from(self.generation)[0]
        if generation == self.seen:
            return
        self.entries, self.seen = self._read(), generation
        for name, region in list(self.regions.items()):
            if self.entries.get(name, {}).get("id") != region.rid:
                self._retire(name)

    def _retire(self, name: str) -> None:
        """Drop this worker's copy of region `name`: its descriptors close now, or when its last lease goes."""
        region = self.regions.pop(name, None)
        if region is not None:
            region.retired = True
            if region.leases == 0:
                region.close()

    def _lock_file(self, rid: str) -> Path:
        return self.dir / f"region-{rid}.lock"

    def _open(self, name: str, entry: dict[str, Any]) -> Region:
        """A region another worker registered, opened here and checked as at its registration."""
        fd, writable = self.policy.open(entry["key"], entry["offset"], entry["byte_size"], entry["read_only"])
        try:
            lock_fd = os.open(self._lock_file(entry["id"]), os.O_RDWR | os.O_CLOEXEC)
        except OSError:  # unregistered meanwhile
            os.close(fd)
            raise
        return Region(name, entry["key"], entry["offset"], entry["byte_size"], writable, entry["id"], fd, lock_fd)

    # -- the routes' operations -----------------------------------------------------------------------
    def register(self, name: str, body: object) -> None:
        """Open `body`'s {key, offset, byte_size[, read_only]} as region `name`: 400 for a taken name or a full
        table, 403 for a key or an object that may not be registered."""
        if not NAME.fullmatch(name):
            raise bad_request(f"name: {name!r} is not a region name (1 to 128 of letters, digits, '_', '.', ':', '-')")
        if not isinstance(body, dict) or "key" not in body or "byte_size" not in body:
            raise bad_request('body: expected {"key": KEY, "offset": N, "byte_size": N}')
        unknown = sorted(map(str, set(body) - set(REGISTER_FIELDS)))
        if unknown:
            raise bad_request(f"body.{unknown[0]}: unknown field; a region has {', '.join(REGISTER_FIELDS)}")
        offset, size = count("offset", body.get("offset", 0), 0), count("byte_size", body["byte_size"], 1)
        read_only = body.get("read_only", False)
        if not isinstance(read_only, bool):
            raise bad_request(f"read_only: expected true or false, got {read_only!r}")
        self.policy.check_key(body["key"])  # a refused key touches no file, ours included
        with self.mutex:
            self._sync()  # retire the regions other workers unregistered: each holds two descriptors
            with self._locked() as entries:
                if name in entries:
                    raise bad_request(f"name: region {name!r} is already registered; unregister it first")
                if len(entries) >= MAX_REGIONS:
                    raise bad_request(f"name: {MAX_REGIONS} regions are registered already; unregister some first")
                rid = secrets.token_hex(8)
                fd, writable = self.policy.open(body["key"], offset, size, read_only)
                try:
                    lock_fd = os.open(self._lock_file(rid), os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
                except OSError:
                    os.close(fd)
                    raise
                region = Region(name, body["key"], offset, size, writable, rid, fd, lock_fd)
                entries[name] = region.entry()
            self._retire(name)  # a stale copy (unregistered elsewhere since the sync above) is closed, not overwritten
            self.regions[name] = region

    def unregister(self, name: str | None) -> None:
        """Forget one region (or all) in every worker; 409, and nothing forgotten, while a request holds one.
        An unknown name is nothing to do (and opens no file)."""
        with self.mutex:
            self._sync()
            if not self.entries or (name is not None and name not in self.entries):
                return
            with self._locked() as entries:
                names = [n for n in ([name] if name is not None else list(entries)) if n in entries]
                locks: list[int] = []
                try:
                    for n in names:
                        locks.append(os.open(self._lock_file(entries[n]["id"]), os.O_RDWR | os.O_CLOEXEC))
                        try:
                            fcntl.flock(locks[-1], fcntl.LOCK_EX | fcntl.LOCK_NB)  # fails while any request holds it
                        except BlockingIOError:
                            raise ApiError(
                                409, f"name: region {n!r} is in use by a request; unregister it when it finishes"
                            ) from None
                    for n in names:
                        self._lock_file(entries.pop(n)["id"]).unlink()
                finally:
                    for fd in locks:
                        os.close(fd)
            self._sync()

    def status(self, name: str | None) -> list[dict[str, Any]]:
        """Triton's status list: every region, or the one named (404 when unknown)."""
        with self.mutex:
            self._sync()
            entries = dict(self.entries)
        if name is not None and name not in entries:
            raise ApiError(404, f"name: no region {name!r} is registered")
        return [{k: e[k] for k in STATUS_FIELDS} for n, e in entries.items() if name is None or n == name]

    def lease(self, field: str, name: object) -> Region:
        """The region `name`, leased for a request: 400 when it is not registered (or cannot be opened any more)."""
        with self.mutex:
            self._sync()
            region = self.regions.get(name) if isinstance(name, str) else None
            if region is None and isinstance(name, str) and name in self.entries:
                try:
                    region = self.regions[name] = self._open(name, self.entries[name])
                except (ApiError, OSError):
                    raise bad_request(
                        f"{field}: region {name!r} is registered, but its object can no longer be opened"
                    ) from None
            if region is None:
                raise bad_request(f"{field}: no shared-memory region {name!r} is registered")
            region.acquire()
            self._sync()  # unregistered while we waited for the lock: let go
            if region.retired:
                region.release()
                raise bad_request(f"{field}: no shared-memory region {name!r} is registered")
            return region

    def release(self, region: Region) -> None:
        with self.mutex:
            region.release()

    def close(self) -> None:
        with self.mutex:
            for region in self.regions.values():
                region.retired = True
                if region.leases == 0:
                    region.close()
            self.regions.clear()
            self.generation.close()
        if self.own_dir:
            shutil.rmtree(self.dir, ignore_errors=True)


class ReadOffLoop(Exception):
    """A decode on the event loop reached a large shared-memory read: nothing was read; decode it in a thread."""


class Lease:
    """The regions one request reads or writes, held from its parsing until its outputs are placed.

    A region is kept as it was when the request first named it, so a name registered again meanwhile (possible
    only once no request holds it) never redirects this request's bytes. Once released, a lease takes no region
    again: a body still decoding in a worker thread after its request ended (its client went away) would hold it
    for ever."""

    def __init__(self, registry: Registry | None) -> None:
        self.registry = registry
        self.held: dict[str, Region] = {}
        self.over = False  # released: the request has ended
        self.read_bytes = 0  # read from regions so far, for this request's inputs
        self.loop_thread: int | None = None  # set by service.decode_pool.DecodePool.run: reads there may not be large

    def budget(self, field: str, size: int) -> None:
        """Count `size` more bytes of this request's shared-memory inputs before a byte is read or allocated: 413
        past the registry's `max_read_bytes` (a 1 GiB region must not make a 249-byte request cost 1 GiB); a large
        read asked for on the event loop raises ReadOffLoop instead, so that the decode runs again in a thread."""
        if self.registry is None:
            raise bad_request(f"{field}: {DISABLED}")
        limit = self.registry.max_read_bytes
        if self.read_bytes + size > limit:
            raise ApiError(
                413,
                f"{field}: {size} bytes, with the {self.read_bytes} already read, over the {limit} bytes one request "
                "may read from shared memory (PLANS_MAX_SHM_READ_BYTES, else PLANS_MAX_BODY_BYTES)",
            )
        if size >= self.registry.offload_bytes and threading.get_ident() == self.loop_thread:
            raise ReadOffLoop(field)
        self.read_bytes += size

    def _region(self, field: str, name: object) -> Region:
        if self.registry is None:
            raise bad_request(f"{field}: {DISABLED}")
        with self.registry.mutex:  # the decode thread and the loop's release
            if self.over:
                raise bad_request(f"{field}: the request ended before its shared memory was read")
            if isinstance(name, str) and name in self.held:
                return self.held[name]
            region = self.registry.lease(field, name)
            self.held[region.name] = region
            return region

    def read(self, field: str, region: object, offset: int, size: int) -> np.ndarray:
        """`size` bytes at `offset` (an int >= 0, checked by the caller) of the region named `region`, copied;
        counted against the request's budget, and the range checked against the region, before anything is read."""
        self.budget(field, size)
        return self._region(field, region).read(field, offset, size)

    def reserve(self, field: str, region: object, offset: int, size: int) -> None:
        """Check and lease an output's range when its request is parsed, before any inference."""
        self._region(field, region).check(field, offset, size, write=True)

    def write(self, field: str, region: object, offset: int, array: np.ndarray) -> None:
        """Place an output array at `offset` of the region named `region` (reserved when parsed)."""
        self._region(field, region).write(field, offset, array)

    def release(self) -> None:
        """Let go of every region, for good (idempotent): once the outputs are placed, or the request failed."""
        if self.registry is None:  # nothing is held without a registry
            self.over = True
            return
        with self.registry.mutex:
            self.over = True
            for region in self.held.values():
                self.registry.release(region)
            self.held.clear()

    def __enter__(self) -> Lease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class Hold:
    """A request's shared-memory lease, released once neither the request nor a running batch still needs it."""

    def __init__(self, lease: Lease) -> None:
        self.lease, self.holders = lease, 1  # the request itself

    def acquire(self) -> None:
        self.holders += 1

    def release(self) -> None:
        self.holders -= 1
        if self.holders == 0:
            self.lease.__exit__(None, None, None)
