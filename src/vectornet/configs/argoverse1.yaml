# The measured Argoverse 1 recipe (README, Results; docs/results/argoverse1-val-vectornet.json): the default model and
# the paper's schedule, with the Laplace trajectory loss and without node completion. The README trains it on the
# moving vehicles (--targets all --target-min-motion 2 --partial-history) plus the focal agents:
#   vectornet train --config src/vectornet/configs/argoverse1.yaml --train CACHES... --val CACHE --run-dir DIR
model:
  node_completion: false
train:
  traj_nll: laplace
