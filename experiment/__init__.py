"""The paper's evaluation: metrics over recorded rollouts, statistics, and (later) the experiment plan.

Layering: ``experiment`` may import ``controller``, ``storage`` and ``policy``; only ``server`` imports it.
"""
