"""Stage 1: the dual-view, action-anchored latent action model (sampler, model, losses, trainer)."""
