# Intelligent Trial and Error (Cully et al. 2015, docs/damage.md): a biped whose left knee motor has 30 % of its
# strength adapts by trying gaits of the map `biped-walks` (build it first with examples/biped-map-elites.yaml),
# chosen by M-BOA, until the best real performance reaches 0.9 of the highest predicted one.
name: biped-ite-weak-knee
robot:
  name: biped
  strength_knee_left: 0.3
task:
  name: walk
  duration_s: 5.0
algorithm:
  kind: ite
  max_trials: 20
budget:
  max_trials: 20
model:
  meta: biped-walks
seed: 0
