"""Figures of runs (:mod:`.report`) and the drawing helpers (:mod:`.render`)."""
