"""Meta-RL across robot configurations (Saemundsson, Hofmann & Deisenroth, UAI 2018): the shared model.

Stands on ``gp`` (it exports to ``gp.sparse_dynamics.SparseGPDynamics``, which the GP-MPC planner and the
few-shot inference read); independent of the other methods. Modules, with their public names:

* ``lvgp`` - the latent-variable sparse variational GP: its ELBO, training, export and few-shot inference of a
  configuration's latent: ``LVGPConfig``, ``LVGPModel``, ``LatentGP``, ``Standardisation``, ``elbo_terms``,
  ``export_dynamics``, ``infer_latent``, ``insert_latent``, ``train_lvgp``.
"""

from workers.algorithms.meta.lvgp import (
    LatentGP,
    LVGPConfig,
    LVGPModel,
    Standardisation,
    elbo_terms,
    export_dynamics,
    infer_latent,
    insert_latent,
    train_lvgp,
)

__all__ = ["LVGPConfig", "LVGPModel", "LatentGP", "Standardisation", "elbo_terms", "export_dynamics", "infer_latent",
           "insert_latent", "train_lvgp"]
