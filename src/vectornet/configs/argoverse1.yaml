# The best measured Argoverse 1 recipe (README, Results): the default model and the paper's schedule, with the
# Laplace trajectory loss and without node completion. The README trains it on the moving-vehicle cache plus
# the focal agents of five windows:
#   vectornet train --config src/vectornet/configs/argoverse1.yaml --train CACHES... --val CACHE --run-dir DIR
model:
  node_completion: false
train:
  traj_nll: laplace
