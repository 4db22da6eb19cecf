"""``python -m workers.learner``: the learner service (what ``gplab learner`` runs)."""

import sys

from workers.learner.service import main

sys.exit(main())
