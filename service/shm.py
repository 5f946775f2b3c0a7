"""System shared memory (Triton's V2 extension): regions a colocated client registers by POSIX key.

A region is a byte range of one object under /dev/shm, mapped once at registration. A request reads its
tensors as numpy views on the mapping (no copy) and may write outputs into it. Every offset and size is
checked against the region before any byte is touched. A request holds a `Lease` on the regions it names
until its response is built; unregistering a region meanwhile is refused (409), and even then the mapping
lives on as long as any view of it does, so nothing in flight can lose its memory. No FastAPI here.
"""
from __future__ import annotations

import mmap
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.errors import ApiError, bad_request

SHM_DIR = Path("/dev/shm")
KEY = re.compile(r"/?[A-Za-z0-9_][A-Za-z0-9_.-]{0,254}")  # one file name under /dev/shm, optionally with shm_open's leading slash
NAME = re.compile(r"[A-Za-z0-9_.:-]{1,128}")
MAX_REGIONS = 256
DISABLED = "shared memory is not enabled on this server (PLANS_SHARED_MEMORY=true turns it on)"


def key_path(key: object) -> Path:
    """The file a POSIX shared-memory key names; 400 for anything that is not one name directly under /dev/shm."""
    if not isinstance(key, str) or not KEY.fullmatch(key) or key.lstrip("/") in (".", ".."):
        raise bad_request(f"key: {key!r} is not a POSIX shared-memory key (one name of letters, digits, '_', '.', '-', after an optional '/')")
    return SHM_DIR / key.lstrip("/")


def count(field: str, value: object, low: int) -> int:
    """An integer field of at least `low`, or 400 naming it."""
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise bad_request(f"{field}: expected an integer >= {low}, got {value!r}")
    return value


@dataclass(eq=False)
class Region:
    """A registered region: bytes [offset, offset + byte_size) of the object `key`, and its mapping."""

    name: str
    key: str
    offset: int
    byte_size: int
    mapping: mmap.mmap
    writable: bool
    leases: int = 0

    def status(self) -> dict[str, Any]:
        return {"name": self.name, "key": self.key, "offset": self.offset, "byte_size": self.byte_size}

    def view(self, field: str, offset: int, size: int, write: bool = False) -> memoryview:
        """Bytes [offset, offset + size) of the region, checked against it and against the object's current size."""
        if offset + size > self.byte_size:
            raise bad_request(f"{field}: offset {offset} + {size} bytes runs past region {self.name!r} of {self.byte_size} bytes")
        if write and not self.writable:
            raise bad_request(f"{field}: region {self.name!r} is read-only to the server; outputs cannot be placed there")
        if self.mapping.size() < self.offset + self.byte_size:  # the owner shrank the object: reading past its end would fault
            raise bad_request(f"{field}: region {self.name!r} no longer fits its object {self.key!r} (truncated after registration)")
        start = self.offset + offset
        return memoryview(self.mapping)[start:start + size]


def map_region(name: str, key: object, offset: object, byte_size: object) -> Region:
    """Open and map a POSIX shared-memory object; 400 naming the field for every way it cannot be a region."""
    path = key_path(key)
    offset, byte_size = count("offset", offset, 0), count("byte_size", byte_size, 1)
    writable, flags = True, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC
    try:
        try:
            fd = os.open(path, flags)
        except PermissionError:
            writable, fd = False, os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except FileNotFoundError:
        raise bad_request(f"key: no shared-memory object {key!r} (create it before registering)") from None
    except OSError as exc:  # ELOOP for a symlink, EACCES, ...
        raise bad_request(f"key: cannot open shared-memory object {key!r} ({os.strerror(exc.errno)})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise bad_request(f"key: {key!r} is not a shared-memory object")
        if offset + byte_size > info.st_size:
            raise bad_request(f"byte_size: offset {offset} + byte_size {byte_size} runs past the {info.st_size}-byte object {key!r}")
        mapping = mmap.mmap(fd, info.st_size, access=mmap.ACCESS_WRITE if writable else mmap.ACCESS_READ)
    finally:
        os.close(fd)  # the mapping keeps its own descriptor
    return Region(name, key, offset, byte_size, mapping, writable)


class Registry:
    """The registered regions of one server process, by name."""

    def __init__(self) -> None:
        self.regions: dict[str, Region] = {}

    def register(self, name: str, body: object) -> None:
        """Map `body`'s {key, offset, byte_size} under `name`; 400 when the name is taken or the table is full."""
        if not NAME.fullmatch(name):
            raise bad_request(f"name: {name!r} is not a region name (1 to 128 of letters, digits, '_', '.', ':', '-')")
        if not isinstance(body, dict) or "key" not in body or "byte_size" not in body:
            raise bad_request("body: expected {\"key\": KEY, \"offset\": N, \"byte_size\": N}")
        if name in self.regions:
            raise bad_request(f"name: region {name!r} is already registered; unregister it first")
        if len(self.regions) >= MAX_REGIONS:
            raise bad_request(f"name: {MAX_REGIONS} regions are registered already; unregister some first")
        self.regions[name] = map_region(name, body["key"], body.get("offset", 0), body["byte_size"])

    def unregister(self, name: str | None) -> None:
        """Forget one region (or all); 409 while a request holds it. An unknown name is nothing to do."""
        names = [name] if name is not None else list(self.regions)
        busy = [n for n in names if n in self.regions and self.regions[n].leases]
        if busy:
            raise ApiError(409, f"name: region {busy[0]!r} is in use by {self.regions[busy[0]].leases} request(s); unregister it when they finish")
        for n in names:
            self.regions.pop(n, None)  # the mapping closes when the last view of it goes

    def status(self, name: str | None) -> list[dict[str, Any]]:
        """Triton's status list: every region, or the one named (404 when unknown)."""
        if name is None:
            return [r.status() for r in self.regions.values()]
        if name not in self.regions:
            raise ApiError(404, f"name: no region {name!r} is registered")
        return [self.regions[name].status()]

    def close(self) -> None:
        self.regions.clear()


class Lease:
    """The regions one request reads or writes, held from its decoding until its response is built."""

    def __init__(self, registry: Registry | None) -> None:
        self.registry = registry
        self.held: list[Region] = []

    def view(self, field: str, region: object, offset: int, size: int, write: bool = False) -> memoryview:
        """`size` bytes at `offset` (checked by the caller: an int >= 0) of the region named `region`: 400 when disabled, unknown or out of range."""
        if self.registry is None:
            raise bad_request(f"{field}: {DISABLED}")
        found = self.registry.regions.get(region) if isinstance(region, str) else None
        if found is None:
            raise bad_request(f"{field}: no shared-memory region {region!r} is registered")
        view = found.view(field, offset, size, write)
        if found not in self.held:
            found.leases += 1
            self.held.append(found)
        return view

    def __enter__(self) -> Lease:
        return self

    def __exit__(self, *exc: object) -> None:
        for region in self.held:
            region.leases -= 1
        self.held.clear()
