"""Quality diversity for damage recovery: the MAP-Elites behaviour map and Intelligent Trial and Error's M-BOA.

Stands on NumPy and BoTorch alone (imports no other ``workers.algorithms`` package). Modules, with their
public names:

* ``archive`` - the grid archive over a behaviour-descriptor box, elitist insertion, QD-score, coverage,
  the heat-map grid: ``REJECTED``, ``NEW``, ``IMPROVED``, ``MAX_DESCRIPTOR_DIMS``, ``MAX_PARAMS``,
  ``MAX_CELLS_PER_DIM``, ``MAX_NICHES``, ``Archive``.
* ``variation`` - the random initial batch and offspring by iso+line-DD (Vassiliades & Mouret 2018) or
  Gaussian mutation: ``SIGMA_ISO``, ``SIGMA_LINE``, ``SIGMA_GAUSS``, ``MAX_BATCH``, ``Variation``,
  ``initial_batch``, ``iso_line_dd``, ``gaussian_mutation``, ``propose``.
* ``mboa`` - M-BOA (Cully et al. 2015): a GP over the descriptor space with the map as prior mean, UCB over
  the niches, the stopping rule: ``ITE_LENGTHSCALE``, ``ITE_SIGNAL_VARIANCE``, ``ITE_NOISE``, ``ITE_KAPPA``,
  ``ITE_ALPHA``, ``ITE_BUDGET``, ``POSTERIOR_CHUNK``, ``MAX_PRIOR_NICHES``, ``MAX_TRIALS``, ``MBOATrial``,
  ``MBOA``.
"""

from workers.algorithms.qd.archive import (
    IMPROVED,
    MAX_CELLS_PER_DIM,
    MAX_DESCRIPTOR_DIMS,
    MAX_NICHES,
    MAX_PARAMS,
    NEW,
    REJECTED,
    Archive,
)
from workers.algorithms.qd.mboa import (
    ITE_ALPHA,
    ITE_BUDGET,
    ITE_KAPPA,
    ITE_LENGTHSCALE,
    ITE_NOISE,
    ITE_SIGNAL_VARIANCE,
    MAX_PRIOR_NICHES,
    MAX_TRIALS,
    MBOA,
    POSTERIOR_CHUNK,
    MBOATrial,
)
from workers.algorithms.qd.variation import (
    MAX_BATCH,
    SIGMA_GAUSS,
    SIGMA_ISO,
    SIGMA_LINE,
    Variation,
    gaussian_mutation,
    initial_batch,
    iso_line_dd,
    propose,
)

__all__ = ["IMPROVED", "ITE_ALPHA", "ITE_BUDGET", "ITE_KAPPA", "ITE_LENGTHSCALE", "ITE_NOISE", "ITE_SIGNAL_VARIANCE",
           "MAX_BATCH", "MAX_CELLS_PER_DIM", "MAX_DESCRIPTOR_DIMS", "MAX_NICHES", "MAX_PARAMS", "MAX_PRIOR_NICHES",
           "MAX_TRIALS", "MBOA", "NEW", "POSTERIOR_CHUNK", "REJECTED", "SIGMA_GAUSS", "SIGMA_ISO", "SIGMA_LINE",
           "Archive", "MBOATrial", "Variation", "gaussian_mutation", "initial_batch", "iso_line_dd", "propose"]
