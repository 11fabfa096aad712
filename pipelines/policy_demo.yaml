# Stage 2 on the demo: the tiny offline SmolVLA post-trained for a few hundred updates with the
# Stage 1 teacher (λ warm-up and ramp shortened in proportion: 5 % / 3 % of the run, as 3k / 2k of 60k).
out: outputs/demo/policy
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
  robot_held_out: 1  # the last Marvin episode: what `make demo` deploys the policy on
regularizer:
  enabled: true
  head_width: 64
  warmup_steps: 15
  ramp_steps: 10
steps: 300
batch_size: 8
# The tiny SmolVLA starts from random weights: SmolVLA's preset 1e-4 is for post-training a pretrained
# VLA. On the demo world, 300 updates at 1e-3 took L_R from 2.16 to 1.13 (mean of the first and last 50) with
# the regularizer on and finite; docs/policy.md "Learning curve".
lr: 0.001
save_every: 100
