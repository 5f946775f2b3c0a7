"""service.memory: with the mmap threshold fixed, freed request-sized buffers leave the process (RSS from the kernel).

Each case runs in a fresh interpreter, so that the allocator's state is that of a new server process."""

from __future__ import annotations

import subprocess
import sys

import pytest

from service.memory import fix_mmap_threshold
from tests.helpers.tiny import ROOT

WORKLOAD = """
import resource, sys
from service.memory import fix_mmap_threshold
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize()
if sys.argv[1] == "fixed":
    assert fix_mmap_threshold(128 << 10)
big = bytearray(16 << 20); del big  # a freed 16 MiB mapping: glibc's dynamic rule raises its threshold to it
before, bodies, pins = rss(), [], []
for _ in range(64):
    bodies.append(bytearray(1 << 20))  # a 1 MiB request body
    pins.append(bytearray(4096))  # a small long-lived block allocated after it
del bodies
print((rss() - before) / 2**20)
"""


def retained_mib(mode: str) -> float:
    out = subprocess.run(
        [sys.executable, "-c", WORKLOAD, mode], cwd=ROOT, capture_output=True, text=True, check=True, timeout=60
    )
    return float(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc and glibc's allocator")
def test_freed_bodies_leave_the_process_only_with_the_threshold_fixed():
    # 64 freed 1 MiB bodies: kept in the heap under the dynamic rule (the soak's RSS creep), returned when fixed
    assert retained_mib("dynamic") > 48.0
    assert retained_mib("fixed") < 8.0


def test_zero_leaves_the_allocator_alone():
    assert fix_mmap_threshold(0) is False
