"""From tracks to network inputs: tracklets (:mod:`.tracklets`), cropped and normalised frames
(:mod:`.frames`)."""
