"""``python -m cdgs_gen.apps.cli``: ``cdgs-gen`` (the form ``accelerate launch -m`` needs)."""

import sys

from . import main

sys.exit(main())
