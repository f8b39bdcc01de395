# The paper's exact model: vectornet train --config src/vectornet/configs/paper.yaml ...
model:
  target_skip: false
  cv_residual: false
  history_skip: false
  attention_logit_scale: null
  lane_skip: 0
  agent_skip: 0
