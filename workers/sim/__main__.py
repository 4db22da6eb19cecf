"""``python -m workers.sim``: a simulated robot worker (what ``gplab worker`` runs).

One worker is one core: the BLAS and torch thread pools are set to one thread before NumPy or torch
load (set ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` to override), so a planning controller
(GP-MPC) does not compete with itself or with the other processes of the lab.
"""

import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from workers.sim.service import main  # noqa: E402  (after the thread settings)

sys.exit(main())
