"""``python -m lapclip.diagrams.cli`` (also ``torchrun -m lapclip.diagrams.cli train ...``): the `lapclip` command."""

import sys

from lapclip.diagrams.cli import main

sys.exit(main())
