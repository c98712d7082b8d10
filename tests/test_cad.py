"""Tests for prep.kernel.read: reading STEP / IGES into a `CadModel`, bad input, names, units.

In:  the committed files in sample_cad/ and bad files made from them in tmp_path (empty,
     truncated, mislabelled, gzip-compressed, not CAD at all), read through real OCCT.
Out: assertions on `read_cad` / `sniff_format` / `decode_name` / `find_cad_files`.
Units: mm (OCCT's readers and `CadModel` work in millimetres whatever the file says).

Every bad file must give `prep.errors.CadReadError` whose str() is one line that names the
file and the cause; no other exception type, and never a silently partial model.
"""

from __future__ import annotations

import gzip
import random
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import PANEL, PATCHES, RIM, WHEELS
from OCP.BRepBndLib import BRepBndLib
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge
from OCP.Bnd import Bnd_Box
from OCP.gp import gp_Pnt
from OCP.IFSelect import IFSelect_ReturnStatus
from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer

from prep.kernel.formats import find_cad_files, sniff_format
from prep.kernel.read import decode_name, read_cad
from prep.errors import CadReadError, PrepError

# A syntactically valid AP214 header; DATA sections are appended by the tests.
STEP_HEADER = (
    "ISO-10303-21;\n"
    "HEADER;\n"
    "FILE_DESCRIPTION((''),'2;1');\n"
    "FILE_NAME('t','2025-01-01T00:00:00',(''),(''),'','','');\n"
    "FILE_SCHEMA(('AUTOMOTIVE_DESIGN { 1 0 10303 214 1 1 1 1 }'));\n"
    "ENDSEC;\n"
)
STEP_END = "ENDSEC;\nEND-ISO-10303-21;\n"


# --------------------------------------------------------------------------- helpers


def world_size_mm(model) -> np.ndarray:
    """(dx, dy, dz) of the assembly's world bounding box, mm: each prototype's tight box
    (BRepBndLib.AddOptimal on the exact geometry) carried through its nodes' transforms."""
    boxes: dict[int, np.ndarray] = {}
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    stack = [(r, np.eye(4)) for r in model.roots]
    while stack:
        i, parent = stack.pop()
        node = model.nodes[i]
        world = parent @ np.asarray(node.matrix, dtype=np.float64)
        if node.part is not None:
            if node.part not in boxes:
                box = Bnd_Box()
                BRepBndLib.AddOptimal_s(model.prototypes[node.part].shape, box, False, False)
                assert not box.IsVoid()
                boxes[node.part] = np.array(box.Get()).reshape(2, 3)
            b = boxes[node.part]
            corners = np.array([[b[i][0], b[j][1], b[k][2]]
                                for i in (0, 1) for j in (0, 1) for k in (0, 1)])
            w = corners @ world[:3, :3].T + world[:3, 3]
            lo, hi = np.minimum(lo, w.min(axis=0)), np.maximum(hi, w.max(axis=0))
        stack.extend((c, world) for c in node.children)
    assert np.isfinite(lo).all(), "no node places a prototype"
    return hi - lo


def n_faces(model) -> int:
    return sum(len(p.faces) for p in model.prototypes)


def assert_one_line_naming(err: PrepError, path: Path, cause: str) -> str:
    """str(err) is one line, starts with the path as given, and matches `cause` (regex)."""
    msg = str(err)
    assert msg.strip(), "empty message"
    assert "\n" not in msg and "\r" not in msg, f"message spans lines: {msg!r}"
    assert msg.startswith(f"{path}: "), f"message does not start with the file: {msg!r}"
    assert err.path == str(path), (err.path, str(path))
    assert re.search(cause, msg, flags=re.I), f"cause {cause!r} not in {msg!r}"
    # A file handed to OCCT through a temp copy must still be named as the user gave it.
    assert "prep-gz-" not in msg, f"message names an internal temp file: {msg!r}"
    return msg


# --------------------------------------------------------------------------- bad input


def _empty(p: Path) -> None:
    p.write_bytes(b"")


def _whitespace(p: Path) -> None:
    p.write_bytes(b"  \n\t\r\n   \n\n")


def _truncated_step(p: Path) -> None:
    data = RIM.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _truncated_iges(p: Path) -> None:
    lines = PATCHES.read_bytes().splitlines(keepends=True)
    p.write_bytes(b"".join(lines[:-7]))  # drops the Terminate record and some P lines


def _png(p: Path) -> None:
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + random.Random(1).randbytes(512))


def _random_bytes(p: Path) -> None:
    data = bytearray(random.Random(2).randbytes(4096))
    data[0] = 0x42  # not the gzip magic by accident
    data[10] = 0x0A  # a newline within the 16 bytes the message quotes
    p.write_bytes(bytes(data))


def _text(p: Path) -> None:
    p.write_text("Dear colleague,\nplease find the model attached.\n", encoding="utf-8")


def _garbage_entities(p: Path) -> None:
    p.write_text(STEP_HEADER + "DATA;\n#1 = FOO_BAR('x',1,2);\n#2 = NOT_AN_ENTITY(#1,'y');\n"
                 "#3 = BLAH();\n" + STEP_END, encoding="ascii")


def _no_data(p: Path) -> None:
    p.write_text(STEP_HEADER + "DATA;\n" + STEP_END, encoding="ascii")


def _point_only(p: Path) -> None:
    p.write_text(STEP_HEADER + "DATA;\n#1 = CARTESIAN_POINT('',(0.,0.,0.));\n" + STEP_END,
                 encoding="ascii")


def _syntax_error(p: Path) -> None:
    p.write_text(STEP_HEADER + "DATA;\n#1 = FOO(((;\n#2 = ;\n" + STEP_END, encoding="ascii")


def _wire_only(p: Path) -> None:
    """A real STEP file (written by OCCT) holding one edge: a shape, but no faces."""
    edge = BRepBuilderAPI_MakeEdge(gp_Pnt(0, 0, 0), gp_Pnt(10, 0, 0)).Edge()
    writer = STEPControl_Writer()
    writer.Transfer(edge, STEPControl_AsIs)
    assert writer.Write(str(p)) == IFSelect_ReturnStatus.IFSelect_RetDone


def _step_xml(p: Path) -> None:
    p.write_text('<?xml version="1.0"?>\n<iso_10303_28 xmlns="urn:oid:1.0.10303.28.2.1.1">'
                 "</iso_10303_28>\n", encoding="ascii")


def _gzip_corrupt(p: Path) -> None:
    packed = gzip.compress(RIM.read_bytes())
    p.write_bytes(packed[: len(packed) // 2])


def _gzip_of_truncated_step(p: Path) -> None:
    data = RIM.read_bytes()
    p.write_bytes(gzip.compress(data[: len(data) // 2], mtime=0))


def _gzip_of_text(p: Path) -> None:
    p.write_bytes(gzip.compress(b"just some text, not CAD\n", mtime=0))


BAD_FILES = {
    # id: (file name, maker, cause regex)
    "empty": ("empty.stp", _empty, r"empty"),
    "whitespace": ("blank.step", _whitespace, r"empty"),
    "truncated-step": ("rim_half.step", _truncated_step, r"truncated"),
    "truncated-iges": ("patches_cut.igs", _truncated_iges, r"truncated"),
    "png": ("picture.step", _png, r"not a STEP or IGES"),
    "random-bytes": ("noise.igs", _random_bytes, r"not a STEP or IGES"),
    "text": ("letter.stp", _text, r"not a STEP or IGES"),
    "step-xml": ("model.stp", _step_xml, r"STEP-XML|not supported"),
    "garbage-entities": ("garbage.step", _garbage_entities,
                         r"no entity could be transferred|no surface geometry|zero"),
    "empty-data": ("nodata.step", _no_data,
                   r"no entity could be transferred|no surface geometry|zero"),
    "point-only": ("point.step", _point_only,
                   r"no entity could be transferred|no surface geometry|zero"),
    "wire-only": ("wire.step", _wire_only, r"no surface geometry|zero faces"),
    "syntax-error": ("syntax.step", _syntax_error, r"could not parse"),
    "gzip-corrupt": ("packed.step", _gzip_corrupt, r"gzip"),
    "gzip-truncated-step": ("packed_half.step", _gzip_of_truncated_step, r"truncated"),
    "gzip-text": ("packed_text.stp", _gzip_of_text, r"not a STEP or IGES"),
}


@pytest.mark.parametrize("case", list(BAD_FILES), ids=list(BAD_FILES))
def test_bad_file_gives_one_line_cad_read_error(tmp_path, case):
    name, make, cause = BAD_FILES[case]
    path = tmp_path / name
    make(path)
    with pytest.raises(CadReadError) as info:
        read_cad(path)
    assert type(info.value) is CadReadError
    assert_one_line_naming(info.value, path, cause)


@pytest.mark.parametrize("case", ["empty", "truncated-step", "truncated-iges", "png", "text"])
def test_sniff_format_rejects_before_occt(tmp_path, case):
    name, make, cause = BAD_FILES[case]
    path = tmp_path / name
    make(path)
    with pytest.raises(CadReadError) as info:
        sniff_format(path)
    assert_one_line_naming(info.value, path, cause)


def test_missing_file_and_directory(tmp_path):
    missing = tmp_path / "nope.step"
    with pytest.raises(CadReadError) as info:
        read_cad(missing)
    assert_one_line_naming(info.value, missing, r"cannot read|no such file")
    folder = tmp_path / "folder.step"
    folder.mkdir()
    with pytest.raises(CadReadError) as info:
        read_cad(folder)
    assert_one_line_naming(info.value, folder, r"cannot read|directory")


def test_truncated_step_keeps_header_and_is_still_refused(tmp_path):
    """Cut just before the terminator: everything but END-ISO-10303-21 is there, and OCCT
    would read it happily; prep must not return the partial model."""
    data = RIM.read_bytes()
    cut = data.rindex(b"END-ISO-10303-21")
    path = tmp_path / "no_terminator.step"
    path.write_bytes(data[:cut])
    with pytest.raises(CadReadError) as info:
        read_cad(path)
    assert_one_line_naming(info.value, path, r"truncated")


# --------------------------------------------------------------------------- content over extension


def test_iges_named_step_reads_as_iges(tmp_path, sample_model):
    path = tmp_path / "x.step"
    shutil.copyfile(PATCHES, path)
    assert sniff_format(path) == "iges"
    model = read_cad(path)
    ref = sample_model(PATCHES.name)
    assert model.format == "iges"
    assert model.unit in ("in", "inch")
    assert n_faces(model) == n_faces(ref) == 9
    assert np.allclose(world_size_mm(model)[:2], [600, 600], atol=0.5)


def test_step_named_iges_reads_as_step(tmp_path, sample_model):
    path = tmp_path / "x.igs"
    shutil.copyfile(RIM, path)
    assert sniff_format(path) == "step"
    model = read_cad(path)
    assert model.format == "step"
    assert n_faces(model) == n_faces(sample_model(RIM.name)) > 0
    assert np.allclose(world_size_mm(model), [430, 430, 200], atol=0.5)


def test_comment_before_header_reads(tmp_path, sample_model):
    """A /* comment */ (even several lines, mentioning the header keyword) before
    ISO-10303-21; is legal Part 21 and some exporters write one."""
    path = tmp_path / "commented.step"
    path.write_bytes(b"/* written by some exporter\n   ISO-10303-21 follows */\n\n" + RIM.read_bytes())
    assert sniff_format(path) == "step"
    model = read_cad(path)
    assert model.format == "step"
    assert n_faces(model) == n_faces(sample_model(RIM.name))
    assert np.allclose(world_size_mm(model), [430, 430, 200], atol=0.5)


@pytest.mark.parametrize("source, name", [(RIM, "rim.step.gz"), (RIM, "rim_packed.step"),
                                          (PATCHES, "patches.igs.gz")])
def test_gzip_reads(tmp_path, sample_model, source, name):
    path = tmp_path / name
    path.write_bytes(gzip.compress(source.read_bytes(), mtime=0))
    assert sniff_format(path) == "gzip"
    model = read_cad(path)
    ref = sample_model(source.name)
    assert model.source == str(path)
    assert model.format == ref.format
    assert model.unit == ref.unit
    assert n_faces(model) == n_faces(ref)
    assert np.allclose(world_size_mm(model), world_size_mm(ref), atol=1e-6)


def test_crlf_line_endings_read(tmp_path, sample_model):
    path = tmp_path / "crlf.step"
    path.write_bytes(RIM.read_bytes().replace(b"\n", b"\r\n"))
    model = read_cad(path)
    assert n_faces(model) == n_faces(sample_model(RIM.name))


# --------------------------------------------------------------------------- names


CYRILLIC = "Деталь"


@pytest.mark.parametrize("text", [CYRILLIC, "Сборка1", "Вентиль 3_4 М-М", "Felge_hinten_ä",
                                  "Größe_Ø20", "日本語の部品"])
def test_decode_name_utf8(text):
    raw = text.encode("utf-8").decode("latin-1")  # what OCCT hands over (byte-transparent)
    assert decode_name(raw) == text


@pytest.mark.parametrize("text", [CYRILLIC, "Дет8", "Сборка1", "Вентиль 3_4 М-М", "Корпус-1.2"])
def test_decode_name_cp1251(text):
    raw = text.encode("cp1251").decode("latin-1")
    assert raw != text
    assert decode_name(raw) == text


def test_decode_name_cp1251_mixed_with_latin():
    """A Cyrillic word after a Latin prefix, as in 'Assembly_Вал' (shaft). The Cyrillic
    bytes 0xC2 0xE0 0xEB read as cp1252 give 'Âàë', three accented capitals and smalls in
    a row, which no Western name contains; the Cyrillic reading is the only sensible one."""
    text = "Assembly_Вал"
    assert decode_name(text.encode("cp1251").decode("latin-1")) == text


@pytest.mark.parametrize("text", ["Felge_hinten_ä", "Größe", "Äußere_Schale", "Pièce_usinée"])
def test_decode_name_cp1252(text):
    raw = text.encode("cp1252").decode("latin-1")
    assert decode_name(raw) == text


@pytest.mark.parametrize("text", ["rim_FL", "plain ASCII 1-2_3.step", "", "  padded  "])
def test_decode_name_ascii_unchanged(text):
    assert decode_name(text) == text
    assert decode_name(text, "cp1251") == text


def test_decode_name_keeps_real_code_points():
    """Names that came through STEP's \\X2\\ escapes already hold code points > 255."""
    for text in (CYRILLIC, "Δx_вал", "部品"):
        assert decode_name(text) == text


def test_decode_name_explicit_codepage():
    raw = CYRILLIC.encode("cp1251").decode("latin-1")
    assert decode_name(raw, "cp1251") == CYRILLIC
    raw = "Felge_hinten_ä".encode("cp1252").decode("latin-1")
    assert decode_name(raw, "cp1252") == "Felge_hinten_ä"


def test_step_names_in_cp1251_and_utf8_come_back(tmp_path):
    """End to end through OCCT: a product name written as raw cp1251 bytes and one as raw
    UTF-8 bytes in the STEP file come back as the Cyrillic text."""
    src = RIM.read_bytes()
    assert src.count(b"PRODUCT('rim','rim'") == 1
    for enc in ("cp1251", "utf-8"):
        name = "Обод".encode(enc)
        path = tmp_path / f"rim_{enc}.step"
        path.write_bytes(src.replace(b"PRODUCT('rim','rim'", b"PRODUCT('" + name + b"','" + name + b"'"))
        model = read_cad(path)
        assert [p.name for p in model.prototypes] == ["Обод"], enc
        assert model.nodes[model.roots[0]].name == "Обод", enc


# --------------------------------------------------------------------------- units


def test_metre_file_reads_in_mm(sample_model):
    model = sample_model(WHEELS.name)
    assert model.format == "step"
    assert model.unit in ("m", "metre", "meter")
    size = world_size_mm(model)
    assert abs(size[0] - 4000.0) < 1.0, size  # the 4 m car, X along it
    assert 1500 < size[1] < 2500 and 1000 < size[2] < 1500, size


def test_inch_file_reads_in_mm(sample_model):
    model = sample_model(PATCHES.name)
    assert model.format == "iges"
    assert model.unit in ("in", "inch")
    size = world_size_mm(model)
    assert np.allclose(size[:2], [600.0, 600.0], atol=0.5), size
    assert size[2] < 100, size


@pytest.mark.parametrize("path, size", [(RIM, (430, 430, 200)), (PANEL, (1200, 800, None))])
def test_mm_file_reads_in_mm(sample_model, path, size):
    model = sample_model(path.name)
    assert model.unit in ("mm", "millimetre", "millimeter")
    got = world_size_mm(model)
    for g, want in zip(got, size):
        if want is not None:
            assert abs(g - want) < 0.5, got


def test_wheel_assembly_structure(sample_model):
    """Instancing survives reading: 3 prototypes, 4 nodes each for rim and tyre."""
    model = sample_model(WHEELS.name)
    protos = {p.name: i for i, p in enumerate(model.prototypes)}
    assert set(protos) == {"body", "rim", "tyre"}
    leaves = {n.name: n.part for n in model.nodes if n.part is not None}
    for corner in ("FL", "FR", "RL", "RR"):
        assert leaves[f"rim_{corner}"] == protos["rim"]
        assert leaves[f"tyre_{corner}"] == protos["tyre"]
    assert leaves["body"] == protos["body"]
    colors = {p.name: p.color for p in model.prototypes}
    assert np.allclose(colors["rim"][:3], (0.80, 0.80, 0.82), atol=0.01)
    assert np.allclose(colors["body"][:3], (0.50, 0.02, 0.03), atol=0.01)
    assert model.max_edge_tolerance_mm > 0


# --------------------------------------------------------------------------- finding files


def test_find_cad_files(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    for rel in ("top.step", "a/UPPER.STEP", "a/b/deep.igs", "a/b/x.Iges", "a/readme.txt",
                "a/b/shape.stp.gz", "a/model.STP"):
        (tmp_path / rel).write_bytes(b"x")
    found = find_cad_files([tmp_path, tmp_path / "top.step", tmp_path / "a" / "readme.txt"])
    rel = [str(p.relative_to(tmp_path)) for p in found]
    assert sorted(rel) == rel
    assert set(rel) == {"top.step", "a/UPPER.STEP", "a/b/deep.igs", "a/b/x.Iges", "a/model.STP",
                        "a/readme.txt"}  # a named file is taken whatever its extension
    assert len(rel) == len(set(rel))


def test_reading_does_not_depend_on_xcaf_auto_naming():
    """XCAF's auto-naming is a process-wide switch; code in the same process (the sample
    writer) turns it off. The reader gives the same names either way, leaves the switch
    as it found it, and does not crash: with it off, gmsh/presse_asm.step used to crash
    the process in the name lookup (run in a child here, so a crash fails this test only)."""
    import subprocess
    import sys

    from conftest import CORPUS
    from OCP.XCAFDoc import XCAFDoc_ShapeTool

    names = [p.name for p in read_cad(WHEELS).prototypes]
    XCAFDoc_ShapeTool.SetAutoNaming_s(False)
    try:
        assert [p.name for p in read_cad(WHEELS).prototypes] == names
        assert XCAFDoc_ShapeTool.AutoNaming_s() is False
    finally:
        XCAFDoc_ShapeTool.SetAutoNaming_s(True)
    press = CORPUS / "gmsh" / "presse_asm.step"
    if not press.is_file():
        pytest.skip("../shared/cad_corpus not found: the presse_asm case needs the corpus")
    code = ("from OCP.XCAFDoc import XCAFDoc_ShapeTool; XCAFDoc_ShapeTool.SetAutoNaming_s(False); "
            "from prep.kernel.read import read_cad; "
            f"print(len(read_cad({str(press)!r}).prototypes))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and int(r.stdout.split()[-1]) > 10, (r.returncode, r.stderr[-500:])
