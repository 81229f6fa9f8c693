"""The allocator tuning of CPU training: applied once on Linux glibc."""

import sys

import pytest

from wamcore.train import allocator


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_keep_freed_memory_sets_the_thresholds_once():
    got = allocator.keep_freed_memory()
    assert got["applied"] is True and got["set"] == {"mmap_threshold": True, "trim_threshold": True, "top_pad": True}
    assert allocator.keep_freed_memory() is got  # once per process

