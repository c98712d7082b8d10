"""Read STEP (AP203/214/242) and IGES files into an assembly of B-rep prototypes.

In:  a file path; the format is recognised by content (the extension is only a hint), and
     gzip-compressed files are unpacked first.
Out: `CadModel`: the assembly tree (`prep.mesh.part.Node`, leaves referencing prototypes), the
     prototypes (`CadPrototype`: an OCCT shape, its faces in a fixed order, names, colours),
     the file's own unit and its worst edge tolerance, and what was lost on the way
     (`TransferCheck`: entities OCCT could not read, references to entities that are not
     there, faces that did not transfer). A file that lost any is refused
     (`PartialFileError`) unless the caller allows partial files.
Units: millimetres. The XCAF document's length unit is set to mm, so OCCT scales the file's
unit (inch, metre, ...) while transferring.

The stages that need the exact B-rep (this module, `prep.kernel.sew`, `prep.kernel.tessellate`,
`prep.mesh.tangents`, and `prep.mesh.uv` lazily) import OCP; the mesh-only stages do not.
"""

from __future__ import annotations

import dataclasses
import gzip
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from OCP.BRep import BRep_Builder, BRep_Tool
from OCP.IFSelect import IFSelect_ReturnStatus
from OCP.IGESCAFControl import IGESCAFControl_Reader
from OCP.IGESData import IGESData_UndefinedEntity
from OCP.IGESGeom import IGESGeom_BoundedSurface, IGESGeom_TrimmedSurface
from OCP.IGESSolid import IGESSolid_Face
from OCP.Interface import Interface_CheckTool, Interface_Static
from OCP.Message import Message, Message_Gravity
from OCP.Quantity import Quantity_ColorRGBA
from OCP.ShapeAnalysis import ShapeAnalysis_ShapeTolerance
from OCP.STEPCAFControl import STEPCAFControl_Reader
from OCP.StepGeom import StepGeom_GeometricRepresentationItem
from OCP.StepRepr import StepRepr_DefinitionalRepresentation
from OCP.StepShape import StepShape_FaceSurface, StepShape_TopologicalRepresentationItem
from OCP.TCollection import TCollection_AsciiString, TCollection_ExtendedString
from OCP.TColStd import TColStd_SequenceOfAsciiString
from OCP.TDataStd import TDataStd_Name
from OCP.TDF import TDF_Label, TDF_LabelSequence, TDF_Tool
from OCP.TDocStd import TDocStd_Document
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE
from OCP.TopExp import TopExp
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Compound, TopoDS_Shape
from OCP.TopTools import TopTools_IndexedMapOfShape
from OCP.XCAFDoc import (XCAFDoc_ColorTool, XCAFDoc_ColorType, XCAFDoc_DocumentTool, XCAFDoc_LayerTool,
                        XCAFDoc_ShapeTool)

from prep.errors import CadReadError, PartialFileError
from prep.kernel.formats import gz_temp_dir, sniff_format
from prep.mesh.part import Node

# OCCT's translators print progress ("Total number of loaded entities") to stdout, which
# would corrupt prep's own output; keep only its failures.
for _printer in Message.DefaultMessenger_s().Printers():
    _printer.SetTraceLevel(Message_Gravity.Message_Fail)
# Names OCCT or the exporter make up when the file has none.
_UNINFORMATIVE = re.compile(r"^(NAUO\d*|=>\[[0-9:]*\]|None|SOLID|SHELL|COMPOUND)$")

# Colour kinds in the order they win: a surface colour is what a renderer shows; a generic
# colour applies to everything; a curve colour says nothing about faces.
_COLOR_TYPES = (XCAFDoc_ColorType.XCAFDoc_ColorSurf, XCAFDoc_ColorType.XCAFDoc_ColorGen)


@dataclass(frozen=True, eq=False)
class CadPrototype:
    """One shape that the assembly places one or more times.

    Attributes:
        name: UTF-8 name of the part (product) or the file stem.
        shape: the OCCT shape in its own frame (location moved to the nodes), mm.
        faces: the shape's faces, deduplicated, in the order every later stage indexes them.
        face_colors: (n_faces, 4) float32 linear RGBA; NaN rows where a face has no colour.
        color: (4,) float32 linear RGBA of the part, or None.
        face_layers: per face, the sorted names of the CAD layers (STEP presentation
            layers, IGES levels) that hold it or a shape containing it; () where none.
    """

    name: str
    shape: TopoDS_Shape
    faces: tuple
    face_colors: np.ndarray
    color: np.ndarray | None
    face_layers: tuple[tuple[str, ...], ...] = ()


@dataclass(frozen=True, eq=False)
class CadModel:
    """A read CAD file.

    Attributes:
        source: the path read.
        format: "step" or "iges" (by content).
        unit: the file's own length unit name as written ("mm", "inch", "m", ...).
        nodes, roots: the assembly tree; leaves reference `prototypes` by index.
        prototypes: unique shapes.
        max_edge_tolerance_mm: the worst edge tolerance stored in the file (OCCT's
            ShapeAnalysis): no mesh can be closer to the model than this.
    """

    source: str
    format: str
    unit: str
    nodes: tuple[Node, ...]
    roots: tuple[int, ...]
    prototypes: tuple[CadPrototype, ...]
    max_edge_tolerance_mm: float
    partial: dict | None = None  # `TransferCheck.as_dict()` of a partial file read anyway


# --------------------------------------------------------------------------- what was lost

# Messages kept per file, and the length of each (one line in the report).
MAX_MESSAGES = 5
MAX_MESSAGE_CHARS = 160
# Transfer-check messages that mean the translator dropped the entity. Its other failures
# and warnings are repairs it made ("This edge has null arc length", "Edges were
# intersecting, corrected"), which good files in the corpus carry too.
_DROPPED = ("not translated", "exception", "not mapped", "is incorrect")


@dataclass(frozen=True)
class TransferCheck:
    """What OCCT read and transferred from a file, against what the file declares.

    Attributes (counts of entities, faces):
        entities: entities in the file as OCCT parsed it.
        unreadable: entities dropped for a syntax error (STEP "Undefined Parsing").
        unknown_types: (IGES) entities of a standard type number OCCT does not know.
        unresolved_references: references to entities the file does not hold, or (STEP)
            that geometry or topology makes to an entity of a type it cannot take.
        transfer_failures: entities the translator gave up on (its check list).
        faces_declared: face entities in the file (STEP ADVANCED_FACE / FACE_SURFACE;
            IGES 143, 144, 510); None before the transfer.
        faces_transferred: distinct faces in the transferred shapes; None before it.
        faces_without_geometry: transferred faces with neither a surface nor a triangulation.
        messages: the first `MAX_MESSAGES` of OCCT's messages about the losses.
    """

    entities: int
    unreadable: int = 0
    unknown_types: int = 0
    unresolved_references: int = 0
    transfer_failures: int = 0
    faces_declared: int | None = None
    faces_transferred: int | None = None
    faces_without_geometry: int = 0
    messages: tuple[str, ...] = ()

    @property
    def faces_lost(self) -> int:
        if self.faces_declared is None or self.faces_transferred is None:
            return 0
        # ShapeFix may split a face in two (seen in the corpus); only fewer is a loss.
        return max(0, self.faces_declared - self.faces_transferred)

    @property
    def lost(self) -> int:
        return (self.unreadable + self.unknown_types + self.unresolved_references
                + self.transfer_failures + self.faces_lost + self.faces_without_geometry)

    def summary(self) -> str:
        parts = [(self.unreadable, "unreadable entit{}", "y", "ies"),
                 (self.unknown_types, "entit{} of unknown type", "y", "ies"),
                 (self.unresolved_references, "unresolved or mistyped reference{}", "", "s"),
                 (self.transfer_failures, "entit{} not transferred", "y", "ies"),
                 (self.faces_without_geometry, "face{} without geometry", "", "s")]
        words = [f"{n} {text.format(one if n == 1 else many)}" for n, text, one, many in parts if n]
        if self.faces_lost:
            words.append(f"{self.faces_lost} of {self.faces_declared} faces not transferred")
        return ", ".join(words)

    def as_dict(self) -> dict:
        """The report's "partial" entry: the counts, `lost`, and the first messages."""
        return {"entities": self.entities, "lost": self.lost, "unreadable": self.unreadable,
                "unknown_types": self.unknown_types, "unresolved_references": self.unresolved_references,
                "transfer_failures": self.transfer_failures, "faces_declared": self.faces_declared,
                "faces_transferred": self.faces_transferred, "faces_lost": self.faces_lost,
                "faces_without_geometry": self.faces_without_geometry, "messages": list(self.messages)}


def _one_line(text: str) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= MAX_MESSAGE_CHARS else text[:MAX_MESSAGE_CHARS - 3] + "..."


def _load_check(model, fmt: str) -> TransferCheck:
    """The losses OCCT's reader saw while parsing, before any transfer.

    STEP: the parser files syntax errors and unresolved references in the model's global
    check; a reference to an entity of the wrong or an unknown type (a misspelt type name)
    is dropped with "Entity has illegal type" in the referring entity's own check. Only
    geometry and topology count there: good corpus files carry entity types OCCT does not
    know (PRE_DEFINED_MARKER, CHARACTERIZED_ITEM_WITHIN_REPRESENTATION: PMI and
    presentation) and the illegal-type references to them, and thousands of repaired names
    ("not a quoted String"), and lose no shape. An entity whose own parameters failed is
    kept by the parser as an "error entity" with its check in a report entity, out of reach
    of the check tool: a surface curve that lost its misspelt PCURVE, a definitional
    representation that lost its misspelt 2D B-spline. IGES: its global check holds header
    complaints only; an entity of an unknown standard type number is lost, and so is one
    the parser could not fill (a trimmed surface pointing past the directory: OCCT then
    transfers the orphaned surface on its own, untrimmed, and no face count shows it).
    """
    messages: list[str] = []
    unreadable = unresolved = dropped = unknown = 0
    if not model.NbEntities():
        # An empty DATA section is a syntax error to the parser ("expecting ENTITY") but
        # no entity lost: the transfer's "no entity" error says what the file is.
        return TransferCheck(entities=0)
    if fmt == "step":
        check = model.GlobalCheck()
        for i in range(1, check.NbFails() + 1):
            text = check.CFail(i, True)
            if "Unresolved Reference" in text:
                unresolved += 1
            elif "Parsing" in text or "syntax" in text:
                unreadable += 1
            else:
                continue
            messages.append(_one_line(text))
        # A pcurve's 2D curve sits in a definitional representation, which is neither.
        # isinstance on OCP's downcast wrapper, not IsKind: that costs 1 ms a call (measured:
        # 0.4 s of reading U_Joint_2, whose PMI holds 182 illegal-type references).
        shape_kinds = (StepGeom_GeometricRepresentationItem, StepShape_TopologicalRepresentationItem,
                       StepRepr_DefinitionalRepresentation)

        def illegal_refs(number: int, check) -> None:
            nonlocal dropped
            illegal = [check.CFail(i, True) for i in range(1, check.NbFails() + 1)
                       if "illegal type" in check.CFail(i, True)]
            if illegal and number > 0 and number not in seen and isinstance(model.Value(number), shape_kinds):
                seen.add(number)
                dropped += len(illegal)
                messages.extend(_one_line(f"{_step_id(number)}: {text}") for text in illegal)

        seen: set[int] = set()
        # Before the check tool: it leaves the error entities' checks empty.
        for number in _error_entities(model):
            check = model.ReportEntity(number).Check()
            # An illegal type because the reference is unresolved: counted above already.
            if not any("unresolved" in check.CFail(i, True) for i in range(1, check.NbFails() + 1)):
                illegal_refs(number, check)
        checks = Interface_CheckTool(model).CheckList()
        checks.Start()
        while checks.More():
            illegal_refs(checks.Number(), checks.Value())
            checks.Next()
    else:
        for number in _error_entities(model):
            check = model.ReportEntity(number).Check()
            # Curves and surfaces (1xx), B-rep topology (5xx), subfigures (308, 408); a
            # damaged name, colour or note (406, 314, 212) loses no shape.
            kind = model.Value(number).TypeNumber()
            if check.NbFails() and (100 <= kind < 200 or 500 <= kind < 600 or kind in (308, 408)):
                unreadable += 1
                messages.append(_one_line(f"entity {number} of the file (type {kind}): {check.CFail(1, True)}"))
        entities = model.Entities()
        entities.SelectType(IGESData_UndefinedEntity.get_type_descriptor_s(), True)
        entities.Start()
        while entities.More():
            number = entities.Value().TypeNumber()
            # 600-699 (macro instances) and 5000 up (implementor-defined) are no one's loss.
            if number < 600 or 700 <= number < 5000:
                unknown += 1
                messages.append(f"unknown entity type {number}")
            entities.Next()
    return TransferCheck(entities=int(model.NbEntities()), unreadable=unreadable, unknown_types=unknown,
                         unresolved_references=unresolved + dropped, messages=tuple(messages[:MAX_MESSAGES]))


def _error_entities(model) -> list[int]:
    """Numbers of the entities the parser kept with failed parameters (1-based)."""
    return [i for i in range(1, model.NbEntities() + 1) if model.IsErrorEntity(i)]


def _step_id(number: int) -> str:
    # OCCT keeps neither the #id nor (here) the type name after reading: say where it is.
    return f"entity {number} of the file"


def _faces_declared(model, fmt: str) -> int:
    entities = model.Entities()
    if fmt == "step":
        # FACE_SURFACE and its ADVANCED_FACE; not ORIENTED_FACE, which reuses another face.
        return int(entities.NbTyped(StepShape_FaceSurface.get_type_descriptor_s()))
    return int(sum(entities.NbTyped(t.get_type_descriptor_s())
                   for t in (IGESGeom_TrimmedSurface, IGESGeom_BoundedSurface, IGESSolid_Face)))


def _transfer_check(loaded: TransferCheck, model, process, fmt: str, prototypes) -> TransferCheck:
    """`loaded` completed with what the transfer lost: the translator's dropped entities
    and the faces declared against those in the prototypes."""
    messages = list(loaded.messages)
    failures = 0
    checks = process.CheckList(False)  # False: failures and warnings both
    checks.Start()
    while checks.More():
        check = checks.Value()
        texts = [check.CFail(i, True) for i in range(1, check.NbFails() + 1)]
        # Warnings too where the entity went: "Incorrect Oriented_Edge is not translated"
        # (a misspelt type under an edge loop) is a warning, and so is "not mapped".
        texts += [w for w in (check.CWarning(i, True) for i in range(1, check.NbWarnings() + 1))
                  if "not mapped" in w or "not translated" in w]
        for text in texts:
            if any(key in text.lower() for key in _DROPPED):
                failures += 1
                messages.append(_one_line(f"transfer: {text}"))
        checks.Next()
    faces = TopTools_IndexedMapOfShape()
    bare = 0
    for proto in prototypes:
        for face in proto.faces:
            seen = faces.Extent()
            faces.Add(face)  # one entry per distinct face (prototypes may share faces)
            if faces.Extent() > seen and not _has_geometry(face):
                bare += 1
    declared = _faces_declared(model, fmt)
    check = TransferCheck(entities=loaded.entities, unreadable=loaded.unreadable,
                          unknown_types=loaded.unknown_types,
                          unresolved_references=loaded.unresolved_references,
                          transfer_failures=failures, faces_declared=declared,
                          faces_transferred=int(faces.Extent()), faces_without_geometry=bare)
    if check.faces_lost:
        messages.append(f"{check.faces_lost} of {declared} faces in the file did not transfer")
    if bare:
        messages.append(f"{bare} faces have no surface and no triangulation")
    return dataclasses.replace(check, messages=tuple(messages[:MAX_MESSAGES]))


def _has_geometry(face) -> bool:
    """A surface, or at least a triangulation (AP242 tessellated faces have only that).
    OCP gives None for a null handle."""
    loc = TopLoc_Location()
    return (BRep_Tool.Surface_s(face, loc) is not None
            or BRep_Tool.Triangulation_s(face, loc) is not None)


def _read_error(message: str, path: str, check: TransferCheck) -> CadReadError:
    """A file that gave nothing: a PartialFileError with the counts where it lost
    entities on the way (allowed, and still nothing left), else a plain CadReadError."""
    if check.lost:
        return PartialFileError(message, path, partial=check.as_dict())
    return CadReadError(message, path)


def _refuse_partial(check: TransferCheck, path: str, allow_partial: bool) -> None:
    if check.lost and not allow_partial:
        first = f"; first: {check.messages[0]}" if check.messages else ""
        raise PartialFileError(f"partial file: {check.summary()}{first} (allow_partial converts what "
                               "was read)", path, partial=check.as_dict())


# --------------------------------------------------------------------------- names

def decode_name(raw: str, codepage: str = "auto") -> str:
    """Turn a name OCCT decoded byte-for-byte as ISO 8859-1 into proper text.

    OCCT is told to read STEP strings as ISO 8859-1 because that is byte-transparent: every
    byte survives as one code point, so the original bytes can be recovered here. Strings
    that came through STEP's \\X2\\ escapes hold real code points above 255 and are kept.
    "auto" takes UTF-8 when the bytes are valid UTF-8; otherwise Windows-1251 when most
    letters are high bytes or three come in a row (Cyrillic words), else Windows-1252
    (Western names with the odd umlaut).
    """
    try:
        data = raw.encode("latin-1")
    except UnicodeEncodeError:
        return raw
    if data.isascii():
        return raw
    if codepage != "auto":
        return data.decode(codepage, errors="replace")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        pass
    letters = [b for b in data if chr(b).isalpha() or b >= 0xC0]
    high = sum(1 for b in letters if b >= 0xC0)
    # Three letters in a row from 0xC0 up are a Cyrillic word read as Latin ('Âàë');
    # Western names have their accented letters alone or in pairs ('Größe').
    longest_run = max((len(r) for r in re.findall(rb"[\xc0-\xff]+", data)), default=0)
    if letters and (high / len(letters) > 0.5 or longest_run >= 3):
        return data.decode("cp1251", errors="replace")
    return data.decode("cp1252", errors="replace")


def _label_name(label: TDF_Label, codepage: str) -> str:
    if label.IsNull():  # a reference XCAF could not resolve: FindAttribute would crash
        return ""
    attr = TDataStd_Name()
    if label.FindAttribute(TDataStd_Name.GetID_s(), attr):
        return decode_name(attr.Get().ToExtString(), codepage).strip()
    return ""


def _label_key(label: TDF_Label) -> str:
    entry = TCollection_AsciiString()
    TDF_Tool.Entry_s(label, entry)
    return entry.ToCString()


def _label_color(label: TDF_Label) -> np.ndarray | None:
    rgba = Quantity_ColorRGBA()
    for kind in _COLOR_TYPES:
        if XCAFDoc_ColorTool.GetColor_s(label, kind, rgba):
            rgb = rgba.GetRGB()
            return np.array([rgb.Red(), rgb.Green(), rgb.Blue(), rgba.Alpha()], dtype=np.float32)
    return None


def _location_matrix(loc: TopLoc_Location) -> np.ndarray:
    trsf = loc.Transformation()
    m = np.eye(4)
    for i in range(3):
        for j in range(4):
            m[i, j] = trsf.Value(i + 1, j + 1)
    return m


# --------------------------------------------------------------------------- reading

def read_cad(path: str | os.PathLike, *, codepage: str = "auto", allow_partial: bool = False) -> CadModel:
    """Read a STEP or IGES file through OCCT's XCAF into a `CadModel` in mm.

    Raises CadReadError (one line, naming the file) for empty, truncated, non-CAD or
    unreadable files and for files that transfer no shape; PartialFileError for a file
    that lost entities (`TransferCheck`), unless `allow_partial`: then the model holds what
    was read and its `partial` says what was not. A file whose parse already lost entities
    is refused before the transfer, which can crash OCCT on such data (seen: a segfault
    on a STEP file with four bytes changed).
    """
    # XCAF's auto-naming is process-wide (XCAFDoc_ShapeTool::SetAutoNaming): other code in
    # the process may have turned it off (sample_cad/make_samples.py does, to write exact
    # names), and with it off reading gmsh/presse_asm.step crashed in the name lookup. Read
    # as OCCT's default has it, so names never depend on what ran before; then put it back.
    before = XCAFDoc_ShapeTool.AutoNaming_s()
    XCAFDoc_ShapeTool.SetAutoNaming_s(True)
    try:
        return _read_cad(str(path), codepage, allow_partial)
    finally:
        XCAFDoc_ShapeTool.SetAutoNaming_s(before)


def _read_cad(path: str, codepage: str, allow_partial: bool) -> CadModel:
    fmt = sniff_format(path)
    if fmt == "gzip":
        return _read_gzip(path, codepage, allow_partial)

    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    # Work in mm whatever the file says: OCCT scales on transfer to the document's unit.
    XCAFDoc_DocumentTool.SetLengthUnit_s(doc, 0.001)
    if fmt == "step":
        reader = STEPCAFControl_Reader()
        # Byte-transparent decoding; decode_name() recovers the real text afterwards.
        Interface_Static.SetCVal_s("read.step.codepage", "iso8859-1")
    else:
        reader = IGESCAFControl_Reader()
    reader.SetNameMode(True)
    reader.SetColorMode(True)
    reader.SetLayerMode(True)
    try:
        status = reader.ReadFile(path)
    except Exception as err:  # OCCT raises Standard_Failure subclasses on malformed data
        raise CadReadError(f"OCCT could not parse the {fmt.upper()} file ({err})", path) from err
    if status != IFSelect_ReturnStatus.IFSelect_RetDone:
        raise CadReadError(f"OCCT could not parse the {fmt.upper()} file (status {status.name})", path)
    xs_reader = reader.ChangeReader() if fmt == "step" else reader  # the XSControl_Reader
    loaded = _load_check(xs_reader.Model(), fmt)
    _refuse_partial(loaded, path, allow_partial)
    try:
        ok = reader.Transfer(doc)
    except Exception as err:
        raise CadReadError(f"OCCT failed to transfer the entities ({err})", path) from err
    if not ok:
        raise _read_error("no entity could be transferred to a shape (unreadable entities)", path, loaded)

    unit = _file_unit(reader, fmt)
    shape_tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    free = TDF_LabelSequence()
    shape_tool.GetFreeShapes(free)
    labels = [free.Value(i) for i in range(1, free.Length() + 1)]
    builder = _TreeBuilder(Path(path).stem, codepage, _layer_faces(doc, codepage))
    if fmt == "iges":
        # IGES has no product structure: a file of loose patches is one part to be sewn.
        builder.add_merged(labels)
    else:
        for label in labels:
            idx = builder.add_label(label, parent_color=None)
            if idx is not None:
                builder.roots.append(idx)
    check = _transfer_check(loaded, xs_reader.Model(), xs_reader.WS().TransferReader().TransientProcess(),
                            fmt, builder.prototypes)
    _refuse_partial(check, path, allow_partial)
    if not builder.prototypes:
        raise _read_error("file holds no surface geometry (zero faces after transfer)", path, check)

    tol = 0.0
    for proto in builder.prototypes:
        if proto.faces:
            tol = max(tol, ShapeAnalysis_ShapeTolerance().Tolerance(proto.shape, 1, TopAbs_EDGE))
    return CadModel(path, fmt, unit, tuple(builder.nodes), tuple(builder.roots),
                    tuple(builder.prototypes), float(tol), check.as_dict() if check.lost else None)


def _read_gzip(path: str, codepage: str, allow_partial: bool) -> CadModel:
    """Unpack a gzip input into a temp folder named after this process (so the batch can
    remove it when it kills this worker mid-read: `prep.kernel.formats.remove_gz_copies`),
    read it, and name the user's file in every message."""
    tmp = gz_temp_dir()
    try:
        plain = os.path.join(tmp, Path(path).stem)
        try:
            with gzip.open(path, "rb") as src, open(plain, "wb") as dst:
                shutil.copyfileobj(src, dst)
        except (OSError, EOFError) as err:
            raise CadReadError(f"corrupt gzip data ({err})", path) from err
        try:
            model = read_cad(plain, codepage=codepage, allow_partial=allow_partial)
        except PartialFileError as err:  # name the file the user gave, not our temp copy
            raise PartialFileError(f"{err.reason} (inside the gzip data)", path, partial=err.partial) from err
        except CadReadError as err:
            raise CadReadError(f"{err.reason} (inside the gzip data)", path) from err
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dataclasses.replace(model, source=path)


def _file_unit(reader, fmt: str) -> str:
    try:
        if fmt == "step":
            lengths, angles, solids = (TColStd_SequenceOfAsciiString() for _ in range(3))
            reader.Reader().FileUnits(lengths, angles, solids)
            if lengths.Length():
                return lengths.Value(1).ToCString().lower() or "mm"
        else:
            name = reader.IGESModel().GlobalSection().UnitName()
            if name is not None:
                return name.ToCString().strip().lower() or "mm"
    except Exception:  # the unit name is informative only; the scaling is OCCT's
        pass
    return "mm"


class _TreeBuilder:
    """Walks XCAF labels into Nodes and de-duplicated prototypes."""

    def __init__(self, stem: str, codepage: str, layers=None):
        self.stem = stem
        self.codepage = codepage
        self.layers = layers
        self.nodes: list[Node] = []
        self.roots: list[int] = []
        self.prototypes: list[CadPrototype] = []
        self._proto_index: dict[tuple, int | None] = {}

    def _new_node(self, name, matrix, children=(), part=None) -> int:
        self.nodes.append(Node(name, matrix, tuple(children), part))
        return len(self.nodes) - 1

    def add_label(self, label: TDF_Label, parent_color) -> int | None:
        """Add the subtree of a free shape or a component label; returns its node index."""
        if XCAFDoc_ShapeTool.IsReference_s(label):
            ref = TDF_Label()
            XCAFDoc_ShapeTool.GetReferredShape_s(label, ref)
            matrix = _location_matrix(XCAFDoc_ShapeTool.GetLocation_s(label))
            name = _label_name(label, self.codepage)
            if _UNINFORMATIVE.match(name):
                name = ""  # the prototype's name says more than "NAUO3" or "=>[0:1:1:2]"
            color = _label_color(label)
            return self._add_definition(ref, matrix, name, color if color is not None else parent_color)
        return self._add_definition(label, np.eye(4), None, parent_color)

    def _add_definition(self, label, matrix, instance_name, inherited_color) -> int | None:
        name = _label_name(label, self.codepage)
        if not name or _UNINFORMATIVE.match(name):
            name = self.stem
        own_color = _label_color(label)
        color = inherited_color if inherited_color is not None else own_color
        if XCAFDoc_ShapeTool.IsAssembly_s(label):
            comps = TDF_LabelSequence()
            XCAFDoc_ShapeTool.GetComponents_s(label, comps, False)  # False: direct children only
            children = []
            for i in range(1, comps.Length() + 1):
                idx = self.add_label(comps.Value(i), color)
                if idx is not None:
                    children.append(idx)
            return self._new_node(instance_name or name, matrix, children)
        shape = XCAFDoc_ShapeTool.GetShape_s(label)
        if shape.IsNull():
            return None
        # The prototype lives in its own frame; any location on the shape goes to the node.
        if not shape.Location().IsIdentity():
            matrix = matrix @ _location_matrix(shape.Location())
            shape = shape.Located(TopLoc_Location())
        key = (_label_key(label), None if color is None else tuple(np.round(color, 6)))
        if key not in self._proto_index:
            faces, face_colors = _faces_and_colors(shape, [label])
            face_layers = _face_layer_names(faces, self.layers)
            if not faces:
                # Wires, points, PMI presentation: nothing to render. Keep the node (its
                # name may matter to the scene) without geometry.
                self._proto_index[key] = None
            else:
                self.prototypes.append(CadPrototype(name, shape, faces, face_colors, color, face_layers))
                self._proto_index[key] = len(self.prototypes) - 1
        return self._new_node(instance_name or name, matrix, (), self._proto_index[key])

    def add_merged(self, labels) -> None:
        """All free shapes as one prototype (IGES files of loose patches)."""
        compound = TopoDS_Compound()
        builder = BRep_Builder()
        builder.MakeCompound(compound)
        colors = []
        for label in labels:
            shape = XCAFDoc_ShapeTool.GetShape_s(label)
            if not shape.IsNull():
                builder.Add(compound, shape)
                colors.append(_label_color(label))
        faces, face_colors = _faces_and_colors(compound, labels)
        if not faces:
            return
        known = [c for c in colors if c is not None]
        color = known[0] if known and all(np.allclose(c, known[0]) for c in known) else None
        self.prototypes.append(CadPrototype(self.stem, compound, faces, face_colors, color,
                                            _face_layer_names(faces, self.layers)))
        self.roots.append(self._new_node(self.stem, np.eye(4), (), 0))


def _faces_and_colors(shape: TopoDS_Shape, labels) -> tuple[tuple, np.ndarray]:
    """The shape's unique faces in explorer order, and a colour per face from the colour
    of any labelled sub-shape (face, shell, solid) or free shape that contains it."""
    fmap = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_FACE, fmap)
    faces = tuple(TopoDS.Face_s(fmap.FindKey(i)) for i in range(1, fmap.Extent() + 1))
    colors = np.full((len(faces), 4), np.nan, dtype=np.float32)
    coloured = []
    for label in labels:
        subs = TDF_LabelSequence()
        XCAFDoc_ShapeTool.GetSubShapes_s(label, subs)
        coloured.extend(subs.Value(i) for i in range(1, subs.Length() + 1))
        if len(labels) > 1:  # merged free shapes: each free label's colour is per face
            coloured.append(label)
    # Larger sub-shapes first, so that a face's own colour overrides its solid's.
    entries = []
    for sub in coloured:
        col = _label_color(sub)
        if col is None:
            continue
        sub_shape = XCAFDoc_ShapeTool.GetShape_s(sub)
        sub_faces = TopTools_IndexedMapOfShape()
        TopExp.MapShapes_s(sub_shape, TopAbs_FACE, sub_faces)
        entries.append((sub_faces.Extent(), sub_faces, col))
    for _, sub_faces, col in sorted(entries, key=lambda e: -e[0]):
        for i in range(1, sub_faces.Extent() + 1):
            j = fmap.FindIndex(sub_faces.FindKey(i))
            if j > 0:
                colors[j - 1] = col
    return faces, colors


def _layer_faces(doc: TDocStd_Document, codepage: str):
    """(a map of every face some layer holds, the layer names of each map entry), or None
    when the file has no layers.

    XCAF attaches a layer to whichever label the file named (an assembly instance, a solid,
    one face), so the layers are resolved down to faces once here. A layer on an instance
    also holds the prototype's own faces (location removed): materials, which layers select,
    belong to the prototype mesh all instances share.
    """
    tool = XCAFDoc_DocumentTool.LayerTool_s(doc.Main())
    layer_labels = TDF_LabelSequence()
    tool.GetLayerLabels(layer_labels)
    if not layer_labels.Length():
        return None
    fmap = TopTools_IndexedMapOfShape()
    names: list[set[str]] = []
    for i in range(1, layer_labels.Length() + 1):
        text = TCollection_ExtendedString()
        if not tool.GetLayer(layer_labels.Value(i), text):
            continue
        name = decode_name(text.ToExtString(), codepage).strip()
        if not name:
            continue
        shapes = TDF_LabelSequence()
        XCAFDoc_LayerTool.GetShapesOfLayer_s(layer_labels.Value(i), shapes)
        for k in range(1, shapes.Length() + 1):
            shape = XCAFDoc_ShapeTool.GetShape_s(shapes.Value(k))
            if shape.IsNull():
                continue
            for s in (shape, shape.Located(TopLoc_Location())):
                sub = TopTools_IndexedMapOfShape()
                TopExp.MapShapes_s(s, TopAbs_FACE, sub)
                for j in range(1, sub.Extent() + 1):
                    idx = fmap.Add(sub.FindKey(j))  # 1-based; an existing key keeps its index
                    if idx > len(names):
                        names.append(set())
                    names[idx - 1].add(name)
    return (fmap, names) if names else None


def _face_layer_names(faces: tuple, layers) -> tuple[tuple[str, ...], ...]:
    """Per face, the sorted names of the layers holding it (see `_layer_faces`)."""
    if layers is None:
        return tuple(() for _ in faces)
    fmap, names = layers
    out = []
    for face in faces:
        j = fmap.FindIndex(face)
        out.append(tuple(sorted(names[j - 1])) if j > 0 else ())
    return tuple(out)
