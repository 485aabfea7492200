"""``python -m characterdesign.hardware servo scan|calibrate|play ...``."""

import sys

from .cli import main

sys.exit(main())
