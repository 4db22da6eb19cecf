"""A toy robot that joins the lab from this one folder (and one registry line in its test): a one-joint
pendulum. Modules: :mod:`.card` (its config and card, import-light), :mod:`.model` (its MJCF), :mod:`.task`
(the swing-up task) and :mod:`.robot` (the MuJoCo simulation)."""
