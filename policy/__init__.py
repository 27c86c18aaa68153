"""Policy learning: ACT (Zhao et al. 2023) with the paper's gripper dynamics loss.

Sits above ``storage`` (it reads the station's LeRobot datasets) and below ``server`` (which
launches training and deployment). Modules: ``config`` (typed presets), ``resnet`` and ``model``
(the network), ``losses``, ``data`` (dataset checks, split, normalization, frame cache, batches),
``checkpoint``, ``train`` (the loop) and ``inference`` (``load_policy``, ``TemporalEnsembler``).
"""
