"""The planar biped: card (:mod:`.card`, import-light: layout, gait search box :data:`.card.GAIT_BOUNDS`),
MJCF model (:mod:`.model`), ``walk`` task (:mod:`.task`), robot (:mod:`.robot`, the MuJoCo simulation) and its
8-parameter finite-state-machine gait controller (:mod:`.gait`)."""
