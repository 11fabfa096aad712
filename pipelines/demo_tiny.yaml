# `umibridge demo --config_path pipelines/demo_tiny.yaml`: the one-minute smoke run.
out: outputs/demo_tiny
scale: tiny
seed: 0
workers: 2
deploy_steps: 30
