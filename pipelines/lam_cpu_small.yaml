# `umibridge train-lam --config_path pipelines/lam_cpu_small.yaml`: what `make lam` runs.
# Stage 1 `full` on the demo world: the cpu-small preset's 6,000 updates, ~15 min on one CPU thread (docs/lam.md).
features: outputs/demo/features
datasets: outputs/demo/datasets
pairs: outputs/demo/pairs
filter: outputs/demo/filter
out: outputs/demo/lam
preset: cpu-small
variant: full
delta_s: 1.0
horizon: 10
weights: [6, 3, 1]
seed: 0
