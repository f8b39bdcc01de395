# The measured Argoverse 1 recipe (README, Results; docs/results/argoverse1-val-vectornet.json). Since 2026-12-16
# these are also the defaults; the file pins them, so the recorded commands reproduce whatever the defaults become.
#   vectornet train --config src/vectornet/configs/argoverse1.yaml --train CACHES... --val CACHE --run-dir DIR
model:
  node_completion: false
train:
  traj_nll: laplace
