"""``python -m eval`` = ``rfac-bench``."""

from eval.cli import main

raise SystemExit(main())
