"""Ego-UMI pairing by DTW in feature space (``umibridge pair``).

:mod:`~umibridge.pairing.config_pairing` holds its config, :mod:`~umibridge.pairing.pairing` the stage
(``run(cfg) -> figures``), :mod:`~umibridge.pairing.paired_dataset` the paired dataset D_EH^P it
writes and its reader. The per-arm activity filter is :mod:`umibridge.filtering`.
"""
