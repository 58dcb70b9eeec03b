"""Workspace tools.

The ros2 fallback CLI (run, topic, node, interface, bag) and the pbf CLI (plan, job,
analyze, demo, report, replay).
"""
