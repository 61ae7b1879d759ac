"""Scores of finished outputs: consistency between frames, fidelity to the observations."""
