"""``python -m workers.sim``: a simulated robot worker (what ``gplab worker`` runs)."""

import sys

from workers.sim.service import main

sys.exit(main())
