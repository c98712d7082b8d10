"""prep: CAD B-rep (STEP/IGES) to shader-ready glTF for real-time design review.

Stages are plain functions over numpy arrays and one frozen `Part` per meshed prototype;
see `prep.mesh.part` for the data model. Units inside prep are millimetres; glTF gets metres.
"""

__version__ = "0.1.0"
