"""``python -m vocabtree``."""

import sys

from .cli import main

sys.exit(main())
