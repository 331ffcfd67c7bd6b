"""``python -m compare`` is ``python -m compare.run``."""

import sys

from compare.run import main

sys.exit(main())
