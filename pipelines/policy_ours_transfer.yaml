# Stage 2, "Ours", transfer setting: cup and snack placement have UMI data only (their robot episodes are dropped).
out: outputs/policy/ours_transfer
policy:
  type: smolvla
  pretrained_path: null  # a LeRobot folder or hub id, e.g. lerobot/smolvla_base; null = the tiny offline SmolVLA
  train_vlm: true  # the paper trains every VLA parameter (SmolVLA's own default freezes the VLM)
  train_vision_encoder: true  # measured cost: docs/policy.md
teacher: outputs/demo/lam
data:
  datasets: outputs/demo/datasets
  umi_dataset: hifi_umi
  robot_dataset: marvin
  features: outputs/demo/features
  filter: outputs/demo/filter
  feature_kind: pooled
  delta_s: 1.0
  seed: 0
  umi_weight: 1.0
  robot_weight: 1.0
  robot_budget: 1.0
  umi_only_tasks:
    - place the cup on the coaster
    - put the snacks into the tray
regularizer:
  enabled: true
  warmup_steps: 3000
  ramp_steps: 2000
steps: 60000
batch_size: 32
save_every: 5000
