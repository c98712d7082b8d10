"""prep: CAD B-rep (STEP/IGES) to shader-ready glTF for real-time design review.

Stages are plain functions over numpy arrays and one frozen `Part` per meshed prototype;
see `prep.mesh.part` for the data model. Units inside prep are millimetres; glTF gets metres.

The library: `prep.convert(path, **options)` converts one file in this process and returns a
`prep.Conversion` (its scene, its typed report, `save(path)`); see `prep.api`.
"""

__version__ = "0.1.0"

# The library's names, loaded on first use (PEP 562): `import prep` alone stays cheap and
# loads neither OCCT nor the mesh stack (worker processes import prep too).
_LAZY = {"convert": "prep.api", "Conversion": "prep.api", "Settings": "prep.config.settings"}
__all__ = ["Conversion", "Settings", "__version__", "convert"]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'prep' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
