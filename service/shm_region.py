"""System shared memory, one region: which objects may be registered, and its bytes through the descriptor.

What may be registered: only keys under `PLANS_SHM_KEY_PREFIX`, naming a regular object owned by the server's
user (or one of `PLANS_SHM_ALLOWED_UIDS`); any other key, a missing object included, gets one 403 that says
nothing about the object. How bytes move: through the region's file descriptor, never a mapping, so that an
object its owner truncates gives a 400, not SIGBUS: `os.preadv` into the request's own buffer for an input
(one copy), `os.pwritev` from the output array for an output. Direction: every region can feed inputs; outputs
go only to a region the server opened read-write (the object's mode lets the server write it, and the register
body did not say `"read_only": true`). The registry of regions shared by the workers is service/shm.py.
No FastAPI here.
"""

from __future__ import annotations

import fcntl
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.errors import ApiError, bad_request

SHM_DIR = Path("/dev/shm")
KEY = re.compile(r"/?[A-Za-z0-9_][A-Za-z0-9_.-]{0,254}")  # one file name under /dev/shm, after an optional '/'
OPEN_FLAGS = os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK  # no symlink; a FIFO cannot block the open


def key_path(key: object) -> Path:
    """The file a POSIX shared-memory key names; 400 for anything that is not one name directly under /dev/shm."""
    if not isinstance(key, str) or not KEY.fullmatch(key) or key.lstrip("/") in (".", ".."):
        raise bad_request(
            f"key: {key!r} is not a POSIX shared-memory key (one name of letters, digits, '_', '.', "
            "'-', after an optional '/')"
        )
    return SHM_DIR / key.lstrip("/")


def count(field: str, value: object, low: int) -> int:
    """An integer field of at least `low`, or 400 naming it."""
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise bad_request(f"{field}: expected an integer >= {low}, got {value!r}")
    return value


@dataclass(frozen=True)
class Policy:
    """Which objects may be registered: the key prefix, and the users (besides the server's) whose objects may."""

    prefix: str = "/plans_"
    owners: frozenset[int] = frozenset()

    def refusal(self, key: str) -> ApiError:
        """The one answer for every object that may not be registered: whether it exists, or its size, untold."""
        return ApiError(
            403,
            f"key: {key!r} may not be registered here (a key starts with {self.prefix!r} and names "
            "a shared-memory object of an allowed owner)",
        )

    def check_key(self, key: object) -> Path:
        """The object's path: 400 for what is not a key, 403 outside the prefix, before any system call."""
        path = key_path(key)
        if not ("/" + str(key).lstrip("/")).startswith(tuple(self.prefix.split(","))):  # one prefix, or several
            raise self.refusal(str(key))
        return path

    def open(self, key: object, offset: int, byte_size: int, read_only: bool) -> tuple[int, bool]:
        """Open a registrable object -> (descriptor, writable); 403 for any key or object this policy refuses."""
        path = self.check_key(key)
        assert isinstance(key, str)
        fd, writable = -1, not read_only
        try:
            try:
                fd = os.open(path, (os.O_RDONLY if read_only else os.O_RDWR) | OPEN_FLAGS)
            except PermissionError:
                if read_only:
                    raise
                fd, writable = os.open(path, os.O_RDONLY | OPEN_FLAGS), False
            info = os.fstat(fd)
        except OSError:  # missing, a symlink, unreadable: the same answer as an object of another user
            if fd >= 0:
                os.close(fd)
            raise self.refusal(key) from None
        if not stat.S_ISREG(info.st_mode) or (info.st_uid != os.geteuid() and info.st_uid not in self.owners):
            os.close(fd)
            raise self.refusal(key)
        if offset + byte_size > info.st_size:
            os.close(fd)
            raise bad_request(f"byte_size: offset {offset} + byte_size {byte_size} runs past the end of object {key!r}")
        return fd, writable


@dataclass(eq=False)
class Region:
    """A registered region as one worker holds it: bytes [offset, offset + byte_size) of the object `key`."""

    name: str
    key: str
    offset: int
    byte_size: int
    writable: bool
    rid: str  # tells a re-registration under the same name from this one
    fd: int
    lock_fd: int  # this worker's descriptor of the region's lock file
    leases: int = 0  # requests of this worker holding it
    retired: bool = False  # no longer in the table: closed when its last lease goes

    def entry(self) -> dict[str, Any]:
        """Its row in the shared table."""
        return {
            "name": self.name,
            "key": self.key,
            "offset": self.offset,
            "byte_size": self.byte_size,
            "read_only": not self.writable,
            "id": self.rid,
        }

    def check(self, field: str, offset: int, size: int, write: bool = False) -> int:
        """The object position of bytes [offset, offset + size) of the region; 400 out of range, or read-only."""
        if offset + size > self.byte_size:
            raise bad_request(
                f"{field}: offset {offset} + {size} bytes runs past region {self.name!r} of {self.byte_size} bytes"
            )
        if write and not self.writable:
            raise bad_request(
                f"{field}: region {self.name!r} is read-only (the server cannot write its object, or "
                "it was registered read_only); outputs cannot be placed there"
            )
        return self.offset + offset

    def truncated(self, field: str) -> ApiError:
        return bad_request(
            f"{field}: region {self.name!r} no longer fits its object {self.key!r} (truncated after registration)"
        )

    def read(self, field: str, offset: int, size: int) -> np.ndarray:
        """A fresh uint8 buffer of bytes [offset, offset + size): a short read (a truncated object) is 400."""
        pos, buf = self.check(field, offset, size), np.empty(size, np.uint8)
        view, done = memoryview(buf), 0
        while done < size:
            got = os.preadv(self.fd, [view[done:]], pos + done)
            if got == 0:
                raise self.truncated(field)
            done += got
        return buf

    def write(self, field: str, offset: int, array: np.ndarray) -> None:
        """The array's bytes into the region at `offset`; 400 when the object no longer reaches that far."""
        data = memoryview(np.ascontiguousarray(array)).cast("B")
        pos = self.check(field, offset, len(data), write=True)
        if os.fstat(self.fd).st_size < pos + len(data):  # a write past the end would grow the object back
            raise self.truncated(field)
        done = 0
        while done < len(data):
            done += os.pwritev(self.fd, [data[done:]], pos + done)

    def acquire(self) -> None:
        if self.leases == 0:
            fcntl.flock(self.lock_fd, fcntl.LOCK_SH)  # waits only while an unregister is deciding
        self.leases += 1

    def release(self) -> None:
        self.leases -= 1
        if self.leases == 0:
            fcntl.flock(self.lock_fd, fcntl.LOCK_UN)
            if self.retired:
                self.close()

    def close(self) -> None:
        os.close(self.fd)
        os.close(self.lock_fd)
