"""``python -m unildr_lab`` is the ``unildr-lab`` console script."""

from .cli import main

raise SystemExit(main())
