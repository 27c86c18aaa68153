"""Deployment of trained policies: checkpoint loading for rollouts and the headless evaluation.

Lives in ``policy/`` (above storage, below server). The rollout machinery itself is in the controller
layer and imports no torch: ``controller.deploy`` (the 25 Hz gripper path, Algorithm 1) and
``controller.policy_runtime`` (schedules, policy thread, replay baseline).
"""
