"""Dataset-reading pipelines around ``dgml``: ``dgml`` trains, calibrates and packs on arrays
and iterables; these modules read the sequence store and drive it.

``train_data`` (splits -> :class:`dgml.data.FrameCache`, the training run), ``calibrate``
(held-out sequences through the streaming estimator -> calibrated checkpoint), ``pretrained``
(simulate, train, calibrate and pack the shipped checkpoints: ``python -m
eval.pipelines.pretrained``).
"""
