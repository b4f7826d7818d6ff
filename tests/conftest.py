"""Test-wide settings: one intra-op thread.

Filters run many tiny kernels; on a shared 2-core machine, torch's thread pool makes them many
times slower under load without changing any number, so tests use one thread.
"""

import torch

torch.set_num_threads(1)
