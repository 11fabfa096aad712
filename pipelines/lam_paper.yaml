# `torchrun --nproc_per_node 8 -m umibridge.cli train-lam --config_path pipelines/lam_paper.yaml`:
# Stage 1 at the paper's scale (512-d latents over the 16x16 ViT-B/14 grid, 450k updates, batch 256
# per rank; docs/lam.md states the parameter count). Paths point at the published feature cache.
features: outputs/paper/features
datasets: outputs/paper/datasets
pairs: outputs/paper/pairs
filter: outputs/paper/filter
out: outputs/paper/lam
preset: paper
variant: full
delta_s: 1.0
horizon: 10
weights: [6, 3, 1]
checkpoint_every: 5000
log_every: 50
seed: 0
