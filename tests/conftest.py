"""Test-wide settings: one intra-op thread; the ``filter_path`` fixture.

Filters run many tiny kernels; on a shared 2-core machine, torch's thread pool makes them many
times slower under load without changing any number, so tests use one thread.
"""

import pytest
import torch

from filterkit import symbolic_filter

torch.set_num_threads(1)


@pytest.fixture(params=["host", "torch"])
def filter_path(request, monkeypatch):
    """Run a test twice: as the Filter chooses (the compiled host path where the models allow
    it, see filterkit.symbolic_filter) and on the torch rules alone."""
    if request.param == "torch":
        monkeypatch.setattr(symbolic_filter, "can_run_symbolic", lambda *args, **kwargs: False)
    return request.param


@pytest.fixture
def host_path_calls(monkeypatch):
    """Counts runs of the compiled host path."""
    calls = []
    original = symbolic_filter.symbolic_filter

    def spy(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(symbolic_filter, "symbolic_filter", spy)
    return calls
