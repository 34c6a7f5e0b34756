"""`python -m gcs_bridge.cli` is the `mavquad` command."""

import sys

from gcs_bridge.cli import main

sys.exit(main())
