"""``python -m filterkit ...``: the command line (see :func:`filterkit.cli.main`)."""

from .cli import main

raise SystemExit(main())
