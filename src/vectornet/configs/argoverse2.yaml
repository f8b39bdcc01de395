# Argoverse 2 at K = 6 (docs/training.md, "K = 6 and Argoverse 2"): the shipped Argoverse 1 recipe
# (configs/argoverse1-mirror.yaml: Laplace trajectory loss, no node completion, mirroring) with six modes, trained
# winner-takes-all on the mode of smallest final displacement, the one minFDE@6 / brier-minFDE@6 score. Not yet
# measured on Argoverse 2.
# The protocol (10 Hz, 5 s of history, 6 s of future) is not set here: the model's horizon and rate come from the
# cache it trains on. Preprocess with the focal track and the scored tracks as targets, then train:
#   vectornet preprocess --format argoverse2 --input av2/train --output caches/av2-train --targets focal_and_scored
#   vectornet train --config src/vectornet/configs/argoverse2.yaml --train caches/av2-train --val caches/av2-val \
#     --run-dir runs/av2
data:
  targets: focal_and_scored       # scenes vectorized in memory (synthetic): the focal and the scored tracks
  synthetic_protocol: argoverse2  # synthetic scenes in Argoverse 2's time split
model:
  modes: 6
  node_completion: false
train:
  traj_nll: laplace
  mirror_prob: 0.5
