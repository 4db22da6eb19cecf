"""``python -m orchestrator`` is the ``gplab`` command."""

import sys

from orchestrator.cli import main

sys.exit(main())
