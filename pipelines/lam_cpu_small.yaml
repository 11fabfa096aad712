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
# The preset's measured loss forms, not the paper's literal ones (docs/lam.md, "Loss forms"); 128-d latents,
# wider than D_U's 100 outputs (docs/lam.md, "Latent size").
feature_l1: mean
rotation_loss: scaled
latent_dim: 128
seed: 0
