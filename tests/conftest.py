"""Test-wide settings: one intra-op thread; the ``filter_path`` fixture.

Filters run many tiny kernels; on a shared 2-core machine, torch's thread pool makes them many
times slower under load without changing any number, so tests use one thread.
"""

import pytest
import torch

from filterkit.fastpaths import host_compiled

torch.set_num_threads(1)


def _switch_off_host_path(monkeypatch) -> None:
    monkeypatch.setattr(host_compiled, "host_kernels", lambda *args, **kwargs: None)


@pytest.fixture(params=["host", "torch"])
def filter_path(request, monkeypatch):
    """Run a test twice: as the Filter chooses (the compiled host path where the models allow
    it, see filterkit.fastpaths.host_compiled; for a few sequences it is taken even where the shared
    covariance path could be) and without the host path (the shared path or the torch rules)."""
    if request.param == "torch":
        _switch_off_host_path(monkeypatch)
    return request.param


@pytest.fixture
def no_host_path(monkeypatch):
    """Switch the compiled host path off: tests of the shared-covariance path at small batches."""
    _switch_off_host_path(monkeypatch)


@pytest.fixture
def host_path_calls(monkeypatch):
    """Counts runs of the compiled host path."""
    calls = []
    original = host_compiled.run_host

    def spy(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(host_compiled, "run_host", spy)
    return calls
