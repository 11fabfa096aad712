"""Stage 2: LAM-regularized post-training of LeRobot VLA policies (SmolVLA, pi0.5).

The policy is trained with its own loss L_R plus a latent regularizer read from its VLM prefix
(:mod:`umibridge.policy.regularizer`) against a frozen Stage 1 teacher
(:mod:`umibridge.policy.teacher`); the saved artifact is a stock LeRobot policy folder
(:mod:`umibridge.policy.export`).
"""
