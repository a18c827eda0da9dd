"""`keep_freed_memory`: a step that frees and reallocates the same large tensors reuses its pages."""

from __future__ import annotations

import subprocess
import sys

import pytest

from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.cpu_memory import keep_freed_memory

# Six steps' worth of the LM head's softmax chunks (8 x 16 MiB each), allocated and freed; the page faults
# of the last three (glibc may still grow its heap by a chunk in the first steps).
ROUNDS = """
import resource, torch
from lerobot_emma.policy.cpu_memory import keep_freed_memory
assert keep_freed_memory()
for round_ in range(6):
    if round_ == 3:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    chunks = [torch.ones(4 * 2**20) for _ in range(8)]
    del chunks
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_reallocated_chunks_reuse_their_pages_once_freed_memory_is_kept():
    """In a fresh process. (With glibc's defaults the same rounds fault in nearly every page again in most
    runs, but not in all, so that side is not asserted.)"""
    result = subprocess.run([sys.executable, "-c", ROUNDS], capture_output=True, text=True, check=True)
    pages = 3 * 8 * 16 * 2**20 // 4096  # three rounds of 8 chunks
    assert int(result.stdout.split()[-1]) < pages // 6  # at most a chunk's pages a round


def test_the_policy_keeps_freed_memory_on_cpu_only_when_asked(monkeypatch):
    from lerobot_emma.policy import modeling_emma

    calls = []
    monkeypatch.setattr(modeling_emma, "keep_freed_memory", lambda: calls.append(1) or True)
    for keep, device in ((True, "cpu"), (False, "cpu"), (True, "meta")):
        config = EmmaConfig(backbone="tiny", device="cpu", dtype="float32", keep_freed_memory=keep)
        config.device = device  # as `lerobot-train` leaves it after picking the device
        modeling_emma.EmmaPolicy(config, defer_backbone=True)
    assert calls == [1]


def test_keep_freed_memory_reports_whether_it_applied():
    assert keep_freed_memory() is sys.platform.startswith("linux")
