"""The planar two-link arm: card (:mod:`.card`, import-light), MJCF model (:mod:`.model`), ``reach`` task
(:mod:`.task`), robot (:mod:`.robot`, the MuJoCo simulation)."""
