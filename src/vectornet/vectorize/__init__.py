"""Polylines to vectors in target-centric frames (paper §3.1)."""
