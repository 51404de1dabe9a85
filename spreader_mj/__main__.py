"""``python -m spreader_mj``: the same as the ``spreader-mj`` command."""

import sys

from spreader_mj.cli import main

sys.exit(main())
