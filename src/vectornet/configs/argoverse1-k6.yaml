# The recorded Argoverse 1 recipe (configs/argoverse1.yaml: the default model and the paper's schedule, with the
# Laplace trajectory loss, without node completion and without mirroring) at K = 6, the Argoverse 1 leaderboard's
# minADE@6 / minFDE@6 / MR@6 / brier-minFDE@6 (docs/training.md, "K = 6 and Argoverse 2"); the horizon (30 steps)
# comes from the cache. It pins the recipe its recorded run used (docs/results/argoverse1-val-vectornet-k6.json):
#   vectornet train --config src/vectornet/configs/argoverse1-k6.yaml --train CACHES... --val CACHE --run-dir DIR
model:
  modes: 6
  node_completion: false
train:
  traj_nll: laplace
  mirror_prob: 0.0
