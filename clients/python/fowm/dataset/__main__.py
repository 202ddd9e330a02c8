"""`python -m fowm.dataset ...`: the dataset converters' command line (`fowm.dataset.cli`)."""

import sys

from fowm.dataset.cli import main

sys.exit(main())
