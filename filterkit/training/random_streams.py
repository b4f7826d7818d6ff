"""Seeds of the trainer's random streams, one per run seed, process rank and purpose."""

from __future__ import annotations

import hashlib


def _stream_seed(seed: int, rank: int, purpose: str) -> int:
    # Hashing keeps the loss and validation streams apart from the window stream (seed + rank)
    # and from each other for every seed and rank, which offsets like seed + 1000 would not.
    digest = hashlib.sha256(f"filterkit/{purpose}/{seed}/{rank}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)
