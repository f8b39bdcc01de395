# The shipped Argoverse 1 recipe, measured best on val (README, Results; the group vectornet of
# docs/results/argoverse1-val-vectornet.json): configs/argoverse1.yaml with left-right mirroring of half the
# training scenes. These are also the defaults since 2026-12-21; the file pins them, so the recorded commands
# reproduce whatever the defaults become.
#   vectornet train --config src/vectornet/configs/argoverse1-mirror.yaml --train CACHES... --val CACHE --run-dir DIR
model:
  node_completion: false
train:
  traj_nll: laplace
  mirror_prob: 0.5
