"""Ego-UMI pairing by DTW in feature space (``umibridge pair``) and the per-arm activity filter
(``umibridge filter``, :mod:`umibridge.pairing.activity`).
"""

from umibridge.pairing.pairing import run_pairing

__all__ = ["run_pairing"]
