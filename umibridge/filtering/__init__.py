"""The per-arm activity filter (``umibridge filter``): idle arms out of Stage 1 and UMI validation.

:mod:`~umibridge.filtering.config_filter` holds its config, :mod:`~umibridge.filtering.activity` the
stage (``run(cfg) -> figures``), :mod:`~umibridge.filtering.activity_masks` the reader of its masks
that the trainers use.
"""
