"""Dataset products of a finished run: one fused shape and one mesh per tracklet, a quality
score per output and per tracklet, and exports in other tools' formats (issue 20).

- :mod:`~kittishape.products.inputs`: a results folder checked, its tracklets' frames;
- :mod:`~kittishape.products.fuse`: a tracklet's outputs and observed crops → one dense shape
  in the tracklet's canonical frame;
- :mod:`~kittishape.products.mesh`: that shape → a cleaned, outward-oriented triangle mesh;
- :mod:`~kittishape.products.quality`: what is known at inference → a calibrated score;
- :mod:`~kittishape.products.produce`: all of it over a results folder (``kittishape fuse``);
- :mod:`~kittishape.products.export`: ``kittishape export`` (PLY, OBJ, npz, PCN's KITTI layout).

The figures against truth are in :mod:`kittishape.research.fuse_eval`, the report's panel in
:mod:`kittishape.figures.products`.
"""
