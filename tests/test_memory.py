"""dhmlite.memory: freed large blocks stay in the process (glibc), checked by the resident
set size of a child process, against the same child with the setting off."""

import subprocess
import sys

import pytest

CHILD = r"""
import os, sys
import numpy as np
from dhmlite.memory import keep_freed_memory
on = keep_freed_memory()
def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
before = rss_mb()
a = np.ones(200 * 2**20, dtype=np.uint8)  # 200 MB, touched
del a
print(on, round(rss_mb() - before))
"""


def _child(env_value: str) -> tuple[bool, int]:
    env = {"DHMLITE_KEEP_MEMORY": env_value, "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, check=True)
    on, kept = out.stdout.split()
    return on == "True", int(kept)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_stays_only_when_asked():
    on, kept = _child("1")
    off, returned = _child("0")
    assert on and not off
    assert kept > 150  # the 200 MB block stayed resident for reuse
    assert returned < 50  # glibc's default hands it back on free
