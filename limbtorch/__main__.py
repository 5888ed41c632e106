"""``python -m limbtorch``: the same as the ``limbtorch`` command."""

from limbtorch.cli import main

raise SystemExit(main())
