"""``python -m rgdagger.collect.bridge``: the same as ``rgdagger-bridge``."""

import sys

from rgdagger.collect.bridge.cli import main

sys.exit(main())
