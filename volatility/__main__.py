"""``python -m volatility`` is the ``volatility`` command."""

import sys

from volatility.cli.main import main

sys.exit(main())
