"""``python -m volatility`` is the ``volatility`` command."""

import sys

from volatility.cli import main

sys.exit(main())
