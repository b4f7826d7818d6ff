"""Command line: ``filterkit demo | compare | train | generate`` (or ``python -m filterkit ...``)."""

from __future__ import annotations

from .entry import main
from .options import TRAINABLE_FILTERS, build_parser

__all__ = ["TRAINABLE_FILTERS", "build_parser", "main"]
