"""Shared test fixtures and helpers, used by every module in tests/.

In:  the committed sample_cad/ files, the shared corpus beside the checkout
     (../shared/cad_corpus, optional) and the Khronos glTF validator (<repo>/.tools, installed
     on first use when node is present).
Out: paths (REPO, SAMPLES, CORPUS and the samples) and `corpus_missing`; the session
     `validator` fixture and `assert_valid`; GLB reading (`read_glb`, `node_matrix`) and
     `read_report`; the samples read and meshed once per session (`sample_model`,
     `sample_mesh`); `proto_from_file` / `step_proto` for a fresh prototype to mesh;
     `batch_wheels` (the wheel assembly through `prep batch`); `signed_volume` of a mesh.
Units: CAD and meshes in mm, part frame; GLB contents as written (metres, Y up).

Helpers are imported by name (`from conftest import read_glb`): pytest puts tests/ on
sys.path, as for quilts.py. Fixtures need no import.
"""

from __future__ import annotations

import json
import shutil
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # lets `pytest tests/...` run from anywhere
    sys.path.insert(0, str(REPO))

from prep.errors import PrepError  # noqa: E402
from prep.gltf import validate  # noqa: E402

SAMPLES = REPO / "sample_cad"
RIM = SAMPLES / "rim.step"                 # one closed solid, mm
PANEL = SAMPLES / "body_panel.step"        # one open B-spline shell, mm
WHEELS = SAMPLES / "wheel_assembly.step"   # body, rim and tyre, wheels instanced 4 times, m
PATCHES = SAMPLES / "patches.igs"          # 9 unsewn B-spline patches, inch
CORPUS = REPO.parent / "shared" / "cad_corpus"
BATCH_TOLERANCE = "0.5"  # mm, `batch_wheels`: coarse, the car body is a 4 m B-spline loft


def corpus_missing() -> str | None:
    """Why the corpus tests cannot run (the skip reason), or None when the corpus is there."""
    if CORPUS.is_dir():
        return None
    return "../shared/cad_corpus not found: corpus tests need the shared data beside the checkout"


def make_samples_module():
    """sample_cad/make_samples.py as a module (its builders: `gearbox_parts`,
    `write_gearbox_parts`, ...)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_samples", REPO / "sample_cad" / "make_samples.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def validator():
    """`validate_gltf`, installing the pinned validator into .tools once if it is missing."""
    if shutil.which("node") is None:
        pytest.skip("node is not on PATH; the Khronos glTF validator needs Node.js")
    if not validate.validator_available():
        try:
            validate.install_validator()
        except PrepError as e:
            pytest.fail(f"{e}\nInstall it by hand, from {REPO}: {validate.INSTALL_COMMAND}")
        problem = validate.validator_problem()
        if problem:
            pytest.fail(problem)
    return validate.validate_gltf


def assert_valid(validator, paths) -> None:
    """Khronos validator: 0 errors and 0 warnings for every file."""
    paths = [str(p) for p in paths]
    reports = validator(paths)
    bad = {}
    for p in paths:
        r = reports[p]
        if r["numErrors"] or r["numWarnings"]:
            bad[Path(p).name] = [(m.get("code"), m.get("message")) for m in r["messages"]
                                 if m.get("severity", 0) <= 1][:5]
    assert not bad, f"validator errors/warnings: {bad}"


# --------------------------------------------------------------------------- reading outputs


def read_glb(path) -> tuple[dict, bytes]:
    """(JSON document, BIN chunk; b"" when there is none) of a GLB file, checking the
    container framing: header length, chunk types, 4-byte JSON padding, a BIN chunk as long
    as it says and holding the whole buffer."""
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    json_len, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A and json_len % 4 == 0
    doc = json.loads(data[20:20 + json_len].decode("utf-8"))
    binary = b""
    if 20 + json_len < len(data):
        bin_len, bin_type = struct.unpack_from("<II", data, 20 + json_len)
        assert bin_type == 0x004E4942
        binary = data[28 + json_len:28 + json_len + bin_len]
        assert len(binary) == bin_len and doc["buffers"][0]["byteLength"] <= bin_len
    return doc, binary


def node_matrix(node: dict) -> np.ndarray:
    """(4, 4) float64 local matrix of a glTF node, metres: its `matrix`, else T * R * S."""
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(node.get("scale", (1.0, 1.0, 1.0)))
    m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return m


def read_report(out: Path) -> dict:
    """The report.json a batch wrote into the output folder `out`."""
    return json.loads((Path(out) / "report.json").read_text(encoding="utf-8"))


def signed_volume(part) -> float:
    """Signed volume enclosed by a Part's triangles, mm^3: positive for a closed mesh wound
    outward (divergence theorem over the triangles)."""
    p, t = part.positions, part.triangles
    return float(np.einsum("ij,ij->i", p[t[:, 0]], np.cross(p[t[:, 1]], p[t[:, 2]])).sum() / 6.0)


# --------------------------------------------------------------------------- samples
# prep.kernel (OCP) is imported inside these, so that modules that never read CAD do not
# load OCCT through this file.


def proto_from_file(path):
    """The single prototype of a CAD file, freshly read through prep's own reader: a copy of
    its own for a test that meshes it (meshing stores the triangulation on the shape)."""
    from prep.kernel.read import read_cad

    model = read_cad(path)
    assert len(model.prototypes) == 1, f"{path}: {len(model.prototypes)} prototypes"
    return model.prototypes[0]


def step_proto(shape, folder: Path, name: str):
    """Write a cadquery shape/workplane to folder/<name>.step and read it back as its single
    prototype, so that the whole reading path (STEP writer, XCAF reader, face order) is in."""
    import cadquery as cq

    path = folder / f"{name}.step"
    cq.exporters.export(shape, str(path))
    return proto_from_file(path)


@pytest.fixture(scope="session")
def sample_model():
    """name -> the CadModel of sample_cad/<name>, read once per session. Shared, so
    read-only: nothing may mesh its prototypes (take `sample_mesh` or `proto_from_file`)."""
    from prep.kernel.read import read_cad

    models = {}

    def get(name: str):
        if name not in models:
            models[name] = read_cad(SAMPLES / name)
        return models[name]

    return get


@pytest.fixture(scope="session")
def sample_mesh():
    """(name, chord_tolerance_mm, **other MeshSettings fields) -> (prototype, Part, MeshReport)
    of sample_cad/<name>'s single prototype, meshed by prep.kernel.tessellate.mesh_prototype
    once per session per settings. Each settings meshes a prototype read for it alone, so
    the triangulation on its shape is that mesh's; Parts are frozen, and tests only read the
    prototype's exact geometry."""
    from prep.kernel.tessellate import MeshSettings, mesh_prototype

    meshes = {}

    def get(name: str, chord_tolerance_mm: float, **kw):
        settings = MeshSettings(chord_tolerance_mm=chord_tolerance_mm, **kw)
        key = (name, settings)
        if key not in meshes:
            proto = proto_from_file(SAMPLES / name)
            part, report = mesh_prototype(proto, settings)
            meshes[key] = (proto, part, report)
        return meshes[key]

    return get


@pytest.fixture(scope="session")
def batch_wheels(tmp_path_factory):
    """sample_cad/wheel_assembly.step through `prep batch --tolerance 0.5 -q` (prep.cli.main,
    in-process), once per session: {"code", "out", "glb", "report", "doc"} (report and doc
    None where the batch wrote none). Tests list `out`: write nothing into it."""
    from prep.cli import main

    out = tmp_path_factory.mktemp("wheels")
    code = main(["batch", str(WHEELS), "-o", str(out), "--tolerance", BATCH_TOLERANCE, "-q"])
    glb = out / "wheel_assembly.glb"
    report = read_report(out) if (out / "report.json").exists() else None
    doc = read_glb(glb)[0] if glb.exists() else None
    return {"code": code, "out": out, "glb": glb, "report": report, "doc": doc}


def processes() -> list[dict]:
    """Every live process, from /proc (no psutil): {"pid", "name", "state", "ppid", "sid",
    "cmdline" (bytes)}; a process that ends while it is read is left out. The fuzzing and
    reliability tests look for workers and processes a batch left behind with it."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_bytes()
            cmdline = (d / "cmdline").read_bytes()
        except OSError:
            continue
        # The name stands in parentheses and may hold spaces or parentheses itself.
        fields = stat[stat.rindex(b")") + 2:].split()
        out.append({"pid": int(d.name), "name": stat[stat.index(b"(") + 1:stat.rindex(b")")].decode(errors="replace"),
                    "state": fields[0].decode(), "ppid": int(fields[1]), "sid": int(fields[3]),
                    "cmdline": cmdline})
    return out


_REPORTS_SEEN: dict[Path, int] = {}  # report.json path -> the mtime_ns last validated


@pytest.fixture(autouse=True)
def reports_match_their_schema(tmp_path_factory):
    """At the end of each test, every report.json written under pytest's base temp
    directory since the last check (this test's and its fixtures') against
    prep/schema/report.schema.json, the schema generated from prep.report.records."""
    yield
    import jsonschema

    from prep.report.records import SCHEMA_PATH

    checker = jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text(encoding="utf-8")))
    for path in tmp_path_factory.getbasetemp().rglob("report.json"):
        mtime = path.stat().st_mtime_ns
        if _REPORTS_SEEN.get(path) == mtime:
            continue
        _REPORTS_SEEN[path] = mtime
        try:
            report = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            continue  # broken on purpose (`prep report`'s error path): prep writes reports atomically
        errors = sorted(checker.iter_errors(report), key=lambda e: str(list(e.absolute_path)))
        if errors:
            where = "/".join(map(str, errors[0].absolute_path))
            pytest.fail(f"{path}: {len(errors)} schema errors; first at {where or '/'}: {errors[0].message}")
