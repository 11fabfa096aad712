# Stage 2, "Robot-only" with 25 % of the robot episodes.
out: outputs/policy/robot_only_budget25
policy:
  type: smolvla
  pretrained_path: null  # a LeRobot folder or hub id, e.g. lerobot/smolvla_base; null = the tiny offline SmolVLA
  train_vlm: true  # the paper trains every VLA parameter (SmolVLA's own default freezes the VLM)
  train_vision_encoder: true  # measured cost: docs/policy.md
data:
  datasets: outputs/demo/datasets
  umi_dataset: hifi_umi
  robot_dataset: marvin
  features: outputs/demo/features
  filter: outputs/demo/filter
  feature_kind: pooled
  delta_s: 1.0
  seed: 0
  umi_weight: 0.0
  robot_weight: 1.0
  robot_budget: 0.25
regularizer:
  enabled: false
steps: 60000
batch_size: 32
save_every: 5000
