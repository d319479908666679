"""``python -m tadp.cli``: the ``tadp`` command."""

import sys

from . import main

sys.exit(main())
