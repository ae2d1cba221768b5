"""The allocator setting that keeps freed memory in the process: fewer page faults, same values."""

import platform
import subprocess
import sys

import pytest
from test_agent import TINY, DotEnv

from sb3_latent_barrier import LatentBarrierAgent, cpu_memory

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Allocates, touches and frees a 128 MiB tensor 10 times; prints the minor page faults of those 10 rounds.
FAULTS_SCRIPT = """
import resource, sys
import torch as th
from sb3_latent_barrier.cpu_memory import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory()
th.ones(2**25).sum()  # one round first: the heap grows once
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    th.ones(2**25).sum()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _page_faults(mode: str) -> int:
    completed = subprocess.run([sys.executable, "-c", FAULTS_SCRIPT, mode], capture_output=True, text=True, timeout=900)
    assert completed.returncode == 0, completed.stderr[-2000:]
    return int(completed.stdout.split()[-1])


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's mallopt")
def test_retained_memory_spares_the_page_faults_of_large_tensors():
    """With glibc's default every 128 MiB tensor is a fresh mmap (32768 pages of 4 KiB fault in); retained, the
    freed pages are reused."""
    default, retained = _page_faults("default"), _page_faults("retain")
    assert default > 10 * 4096  # at least an eighth of the pages fault in each round without the setting
    assert retained < default / 4


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's mallopt")
def test_retain_freed_memory_reports_it_is_in_force():
    assert cpu_memory.retain_freed_memory() is True
    assert cpu_memory.retain_freed_memory() is True  # applied once, still in force


def test_retain_freed_memory_is_false_off_glibc(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(cpu_memory, "_retained", False)
    monkeypatch.setattr(cpu_memory.platform, "system", lambda: "Darwin")
    assert cpu_memory.retain_freed_memory() is False


@pytest.mark.parametrize("retain", [True, False])
def test_agent_applies_the_setting_on_cpu_only_when_asked(monkeypatch: pytest.MonkeyPatch, retain: bool):
    calls = []
    monkeypatch.setattr("sb3_latent_barrier.agent.retain_freed_memory", lambda: calls.append(1) or True)
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), retain_cpu_memory=retain, device="cpu", **TINY)
    assert model.retain_cpu_memory is retain
    assert len(calls) == int(retain)
