"""Experiments beyond the in-domain train/evaluate matrix (issue 5, section 2).

* ``resample``: interim tables at a lower frame rate (Euro-PVI 10 Hz -> the nuScenes 2 Hz), for
  the transfer experiment (nuScenes-trained models evaluated on Euro-PVI) and joint training.
* ``combine``: windows of several datasets as one training set (joint nuScenes + Euro-PVI).
* ``ethucy``: the ETH/UCY leave-one-out experiment.
"""
