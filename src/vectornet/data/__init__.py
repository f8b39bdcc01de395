"""Scenario model, readers per format, synthetic scenes, cache and batching."""
