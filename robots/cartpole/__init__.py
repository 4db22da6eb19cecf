"""The PILCO cart-pole: card (:mod:`.card`, import-light), MJCF model (:mod:`.model`), tasks (:mod:`.task`),
robot (:mod:`.robot`, the MuJoCo simulation)."""
