# The Argoverse 1 recipe recorded from 2026-12-16 to 2026-12-20 (docs/results/argoverse1-val-*.json): the default
# model and the paper's schedule, with the Laplace trajectory loss, without node completion and without mirroring.
# Since 2026-12-21 the defaults also mirror (configs/argoverse1-mirror.yaml); this file pins the recipe the recorded
# commands ran, so they reproduce whatever the defaults become.
#   vectornet train --config src/vectornet/configs/argoverse1.yaml --train CACHES... --val CACHE --run-dir DIR
model:
  node_completion: false
train:
  traj_nll: laplace
  mirror_prob: 0.0
