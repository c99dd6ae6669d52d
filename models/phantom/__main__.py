import sys

from lapclip.models.phantom.cli import main

sys.exit(main())
