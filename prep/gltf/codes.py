"""glTF 2.0 numbers and names that prep's writer and its reader / renderer share.

In:  nothing (constants only; no imports beyond numpy).
Out: the glTF enums prep writes or reads (component types, buffer-view targets, sampler
     filters and wraps, primitive modes, GLB chunk types), the unit scale, the extension
     names, and the keys of `PREP_materials_shading` (prep/schema/) with their types and
     the defaults a reader uses where a file leaves a key out.
Units: `MM_TO_M` turns prep's millimetres into glTF's metres; the PREP keys carry their
     unit in their name where they have one (`flakeFadeStart_m`).

One definition: `prep.gltf.write` writes these numbers, `prep.gltf.read` checks them and
`prep.render.scene` reads the PREP keys (and takes its `Material` defaults) from here, so
writer and renderer cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MM_TO_M = 1e-3

# Accessor component types (glTF 2.0, 3.6.2.2) and the little-endian dtype of each.
BYTE, UNSIGNED_BYTE, SHORT, UNSIGNED_SHORT, UNSIGNED_INT, FLOAT = 5120, 5121, 5122, 5123, 5125, 5126
COMPONENT_DTYPES = {BYTE: np.dtype("<i1"), UNSIGNED_BYTE: np.dtype("<u1"), SHORT: np.dtype("<i2"),
                    UNSIGNED_SHORT: np.dtype("<u2"), UNSIGNED_INT: np.dtype("<u4"),
                    FLOAT: np.dtype("<f4")}
COMPONENT_NAMES = {BYTE: "BYTE", UNSIGNED_BYTE: "UNSIGNED_BYTE", SHORT: "SHORT",
                   UNSIGNED_SHORT: "UNSIGNED_SHORT", UNSIGNED_INT: "UNSIGNED_INT", FLOAT: "FLOAT"}
# Accessor types and their number of components.
TYPE_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}

# Buffer-view targets.
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963

# Primitive modes; prep writes and renders TRIANGLES only.
POINTS, TRIANGLES = 0, 4
MAX_MODE = 6  # TRIANGLE_FAN

# Sampler filters and wraps.
NEAREST, LINEAR = 9728, 9729
NEAREST_MIPMAP_NEAREST, LINEAR_MIPMAP_NEAREST = 9984, 9985
NEAREST_MIPMAP_LINEAR, LINEAR_MIPMAP_LINEAR = 9986, 9987
CLAMP_TO_EDGE, MIRRORED_REPEAT, REPEAT = 33071, 33648, 10497

# GLB container (glTF 2.0, 4.4).
GLB_MAGIC, GLB_VERSION = 0x46546C67, 2  # b"glTF"
CHUNK_JSON, CHUNK_BIN = 0x4E4F534A, 0x004E4942
GLB_MAX_BYTES = 2**32 - 1  # the header stores the length as uint32

# Extensions prep writes (all in extensionsUsed; in extensionsRequired only
# EXT_mesh_gpu_instancing, KHR_mesh_quantization, and EXT_meshopt_compression without fallback).
KHR_MATERIALS_ANISOTROPY = "KHR_materials_anisotropy"
KHR_MATERIALS_CLEARCOAT = "KHR_materials_clearcoat"
KHR_MATERIALS_EMISSIVE_STRENGTH = "KHR_materials_emissive_strength"  # emissiveFactor's intensity above 1
KHR_MATERIALS_IOR = "KHR_materials_ior"
KHR_MATERIALS_SHEEN = "KHR_materials_sheen"
KHR_MATERIALS_TRANSMISSION = "KHR_materials_transmission"
KHR_TEXTURE_TRANSFORM = "KHR_texture_transform"
MSFT_LOD = "MSFT_lod"
EXT_MESH_GPU_INSTANCING = "EXT_mesh_gpu_instancing"
KHR_MESH_QUANTIZATION = "KHR_mesh_quantization"  # integer vertex attributes (prep.gltf.quantize)
EXT_MESHOPT_COMPRESSION = "EXT_meshopt_compression"  # meshoptimizer's codecs per buffer view
# EXT_meshopt_compression's bufferView modes and filters (its spec's enums).
MESHOPT_MODES = ("ATTRIBUTES", "TRIANGLES", "INDICES")
MESHOPT_FILTERS = ("NONE", "OCTAHEDRAL", "QUATERNION", "EXPONENTIAL")
PREP_MATERIALS_SHADING = "PREP_materials_shading"
# Read by prep.render.scene (volume glass), not written.
KHR_MATERIALS_VOLUME = "KHR_materials_volume"

IOR_DEFAULT = 1.5  # KHR_materials_ior's value when the extension is absent


@dataclass(frozen=True)
class ShadingKey:
    """One key of a `PREP_materials_shading` model block.

    kind: "number", "rgb" (three numbers), "texture" (textureInfo: {"index"}) or
        "normalTexture" (normalTextureInfo: {"index", "texCoord", "scale"});
    default: what a reader uses when the key is absent (None for a texture: none);
    minimum / maximum: the schema's bounds for numbers (informational for readers:
        prep's renderer clamps the Blinn exponent, the others it takes as written).
    """

    kind: str
    default: object = None
    minimum: float | None = None
    maximum: float | None = None


# The schema marks most keys required: prep always writes them. The defaults are for other
# writers' files and for blocks written by hand (the renderer then still draws).
NDF_KEYS = {
    "texture": ShadingKey("texture"),
    "scale": ShadingKey("number", 1.0),
    "f0": ShadingKey("rgb", (0.91, 0.92, 0.92)),  # about aluminium's
    "ambient": ShadingKey("rgb", (0.0, 0.0, 0.0)),
    "diffuse": ShadingKey("rgb", (0.0, 0.0, 0.0)),
    "specular": ShadingKey("rgb", (1.0, 1.0, 1.0)),
    # Without a texture the reader builds prep's Gaussian of these widths.
    "sigmaT": ShadingKey("number", 0.05),
    "sigmaB": ShadingKey("number", 0.3),
}
NDF_GAUSSIAN_TEXELS = 64  # the size of that Gaussian table

PAINT_KEYS = {
    "baseColorLUT": ShadingKey("texture"),
    "specularColor": ShadingKey("rgb", (0.0, 0.0, 0.0)),
    "specularExponent": ShadingKey("number", 64.0, 0.0, 256.0),
    "flakeNormalTexture": ShadingKey("normalTexture"),
    "flakeTiling": ShadingKey("number", 1.0),
    "flakeSize_mm": ShadingKey("number"),
    "flakeCoverage": ShadingKey("number"),
    "flakeColor": ShadingKey("rgb", (0.0, 0.0, 0.0)),
    "flakeExponent": ShadingKey("number", 32.0),
    "flakeFadeStart_m": ShadingKey("number", 0.5),
    "flakeFadeEnd_m": ShadingKey("number", 2.0),
    "clearcoatF0": ShadingKey("number", 0.04),  # Schlick f0 of ior 1.5: ((1.5 - 1) / (1.5 + 1))^2
    "orangePeelTexture": ShadingKey("normalTexture"),
    "orangePeelTiling": ShadingKey("number", 1.0),
    "environmentScale": ShadingKey("number", 1.0),
}

# The cloth model (leather, fabric) is glTF's own: core factors, normalTexture with
# KHR_texture_transform's scale as its tiling, and KHR_materials_sheen; prep's renderer reads
# it from there. Its block names the model and carries informational keys only.
CLOTH_KEYS = {
    "tileSize_mm": ShadingKey("number"),
}

SHADING_MODELS = {"ndf": NDF_KEYS, "paint": PAINT_KEYS, "cloth": CLOTH_KEYS}
NORMAL_TEXTURE_SCALE_DEFAULT = 1.0  # normalTextureInfo.scale (glTF 2.0)


def shading_default(model: str, key: str):
    """The reader's value of `key` in a `model` block that leaves it out."""
    return SHADING_MODELS[model][key].default
