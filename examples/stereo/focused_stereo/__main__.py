"""``python -m focused_stereo``: the same as the ``focused-stereo`` command."""

import sys

from focused_stereo.cli import main

sys.exit(main())
