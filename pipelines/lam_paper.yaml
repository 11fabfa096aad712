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
# The paper's losses as written (the preset's too; docs/lam.md, "Loss forms"): l_f's ||.||_1 summed over each
# token's features, L_U's rotation the geodesic angle d_SO(3) in radians; 512-d latents.
feature_l1: sum
rotation_loss: geodesic
latent_dim: 512
checkpoint_every: 5000
log_every: 50
seed: 0
