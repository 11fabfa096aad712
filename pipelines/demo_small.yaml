# `umibridge demo --config_path pipelines/demo_small.yaml`: what `make demo` runs.
out: outputs/demo
scale: small
seed: 0
workers: 2
deploy_steps: 60
