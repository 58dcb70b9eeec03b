"""Simulated PBF plant node.

Runs SCAN job files through the thermal model and publishes coaxial melt-pool frames.
"""
