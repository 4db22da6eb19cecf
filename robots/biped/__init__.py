"""The planar biped: card (:mod:`.card`, import-light: layout, gait search box :data:`.card.GAIT_BOUNDS`, the
behaviour descriptor's names and box), MJCF model (:mod:`.model`, with the damage a config may carry), ``walk``
task (:mod:`.task`), robot (:mod:`.robot`, the MuJoCo simulation, which logs foot contacts), its behaviour
descriptor (:mod:`.descriptor`, the duty factor of each foot) and its 8-parameter finite-state-machine gait
controller (:mod:`.gait`)."""
