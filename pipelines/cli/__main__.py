"""``python -m pipelines.cli ...`` (what ``torchrun -m pipelines.cli train`` needs)."""

import sys

from pipelines.cli.entry import main

sys.exit(main())
