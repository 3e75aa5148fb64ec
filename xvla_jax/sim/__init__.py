"""Closed-loop simulator harness (optional extra `[sim]`): Fetch envs, scripted experts, demos, policy eval.

Nothing here is imported by training or serving code; the modules import mujoco/gymnasium lazily or on use.
"""
