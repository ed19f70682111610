"""``python -m sitl_mock`` is the same as the ``sitl-mock`` command."""

import sys

from .cli import main

sys.exit(main())
