"""YAML job and settings files: read, every value checked with its file and line, before
any work starts.

In:  a YAML file, either a job (`load_job`: inputs, output and settings, e.g.
     configs/nightly.yaml) or settings only (`load_settings`, e.g. configs/draft.yaml), and
     an optional profile name.
Out: one frozen `prep.config.settings.Settings` (for a job, inside a `Job` with resolved
     paths).
Units: the keys' own (prep.config.table; README.md's "Settings" table lists every key).

Every mistake in a file is a `ConfigError` raised before any work starts, one line naming
the file, the line, the key path and the cause:

    configs/nightly.yaml:12: tessellation.angle_deg: 120 is out of range (0, 90]

Layout (every key optional unless marked; unknown keys are errors at every level):

    inputs: [../sample_cad, "../more/*.step"]  # job files only, required: dirs, files, globs
    output: ../out                             # job files only, required: a directory
    profile: draft               # the profile used when the caller names none (or null)
    profiles:                    # named sets of settings; a profile may set any key of any
      draft:  {chord_tolerance_mm: 0.5, angle_deg: 30}        # section, flat, overrides
      final:  {chord_tolerance_mm: 0.02, jobs: 4}             # included
    tessellation: {chord_tolerance_mm: 0.1, angle_deg: 20}    # the tessellation keys
    healing: {sew: true, crease_deg: 30}                      # the healing keys
    uv: {uv_mode: null, mm_per_repeat: 100}                   # the uv keys
    delivery: {deviation_attribute: false}                     # the delivery keys
    scene: {hidden_removal: parts, views: 128, viewpoints: [{position: [1800, -400, 1100]}]}
    jobs: 2                      # the worker count; or a mapping, the jobs section:
    # jobs: {jobs: 2, part_timeout_s: 900, executor: local, allow_partial: false}
    materials:                   # top level only (not in profiles)
      material: null             # or at the top level, as `material:`
      presets:                   # the user's, over prep.materials.presets.PRESETS
        blue_paint: {base: metallic_paint, color: "#1030a0", specular_exponent: 90}
      rules:                     # in order, the first that matches a face wins
        - {name: ["*rim*", "*felge*"], preset: brushed_aluminium}  # part/instance names
        - {color: "#101010", preset: rubber}     # CAD colour, sRGB (or [r, g, b] linear)
        - {layer: "GLAS*", preset: glass}        # CAD layers (IGES levels by number)
        - {preset: plain}                        # the catch-all, last
    overrides:                   # per part name; the first match wins
      - match: "rim*"            # fnmatch glob, case-insensitive, or a list of globs
        chord_tolerance_mm: 0.05 # any key the table marks "per part"
        material: brushed_aluminium
    gltf_format: glb             # the output keys are written at the top level (a job's
    lods: [0.5, 0.1]             # `output:` is its directory); so may the jobs keys and
    part_timeout_s: 900          # `material` be, outside their section

A key is given once: in its section or at the top level, not both.

Precedence, lowest first: the `Settings` defaults, the sections and top-level keys, the
chosen profile (a key it sets replaces the value below, an `overrides:` list the whole
list), then command-line flags (`prep.config.cli_flags`). Setting either chord tolerance at
one level clears the other one from the levels below. Overrides apply per part on top of
all that, except for the keys a command-line flag sets: a flag is the user's last word, so
it also strips those keys from the overrides.

Number syntax: YAML 1.1 (PyYAML) reads `1e-3` as a string; tolerances are naturally
written that way, so number keys also accept an unquoted scalar that is a number in
YAML 1.2. Merge keys (`<<: *anchor`) work as in `yaml.safe_load`; other tags are refused.
"""

from __future__ import annotations

import glob
import math
import os
import re
from dataclasses import dataclass
from typing import Iterable, NoReturn

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from prep.config import checks, table
from prep.config.checks import Invalid, Shape, choice, count, describe, did_you_mean, number, show
from prep.config.settings import Override, Settings
from prep.config.table import TOLERANCES
from prep.errors import ConfigError
from prep.materials.presets import (CLOTH_PATTERNS, DEFAULT_PRESET, MODELS, PRESET_FIELDS, PRESETS, Preset, Rule, derive,
                                    parse_color)

# The sections a file writes as mappings (materials: is read by _materials). There is no
# `output:` section: in a job file `output:` is the output directory, so the output keys,
# like the jobs keys and `material` before their sections existed, sit at the top level.
_MAPPED = ("tessellation", "healing", "uv", "delivery", "scene", "jobs")
_TOP_SECTIONS = ("materials", "output", "jobs")
_SECTION_NAMES = ("materials",) + _MAPPED  # the order of the "known keys" tip
TOP_KEYS = ("overrides",) + tuple(s.key for s in table.TABLE if s.yaml and s.section in _TOP_SECTIONS)
PROFILE_KEYS = tuple(s.key for s in table.TABLE if s.yaml) + ("overrides",)
# Which YAML scalars read as numbers of which kind.
_FLOAT_KEYS = tuple(s.key for s in table.TABLE if s.type in ("float", "float | None"))
_INT_KEYS = tuple(s.key for s in table.TABLE if s.type == "int")


def _yaml_keys(section: str) -> tuple[str, ...]:
    return tuple(k for k in table.SECTION_KEYS[section] if table.BY_KEY[k].yaml)


def _layer(base: dict[str, object], top: dict[str, object]) -> dict[str, object]:
    """`top` over `base`; a chord tolerance in `top` clears the other one from `base`."""
    out = dict(base)
    for a, b in (TOLERANCES, TOLERANCES[::-1]):
        if a in top:
            out[b] = None
    out.update(top)
    return out


# --------------------------------------------------------------------------- the job

@dataclass(frozen=True)
class Job:
    """A conversion run described by a YAML file (the nightly build).

    Attributes:
        inputs: absolute, normalised directories, files or globs (globs kept as globs:
            expand them with expand_inputs()); each matched something when loaded.
        output: absolute, normalised output directory (may not exist yet).
        settings: the settings with the chosen profile applied.
        profile: the chosen profile's name, or None.
        source: the YAML file's path as given.
    """

    inputs: tuple[str, ...]
    output: str
    settings: Settings
    profile: str | None
    source: str


def _has_magic(s: str) -> bool:
    return any(c in s for c in "*?[")


def expand_inputs(inputs: Iterable[str]) -> list[str]:
    """Globs replaced by the paths they match (sorted; `**` recurses); other entries kept.
    Feed the result to prep.kernel.read.find_cad_files, which expands directories."""
    out: list[str] = []
    for item in inputs:
        out.extend(sorted(glob.glob(item, recursive=True)) if _has_magic(item) else [item])
    return out


# --------------------------------------------------------------------------- YAML reading

_MAP = "tag:yaml.org,2002:map"
_SEQ = "tag:yaml.org,2002:seq"
_STR = "tag:yaml.org,2002:str"
_MERGE = "tag:yaml.org,2002:merge"
# YAML 1.2 floats that YAML 1.1 leaves as strings (1e-3, 5E+2, 1.e-3).
_FLOAT_12 = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?")


class _Doc:
    """One YAML file being read: its name for messages and a constructor for scalars."""

    def __init__(self, label: str, loader: yaml.SafeLoader):
        self.label = label
        self.loader = loader
        self.presets: dict[str, Preset] = dict(PRESETS)  # grows by the file's `materials.presets`

    def fail(self, node: Node | None, keypath: str, message: str) -> NoReturn:
        where = f"{self.label}:{node.start_mark.line + 1}" if node is not None else self.label
        reason = f"{keypath}: {message}" if keypath else message
        err = ConfigError(f"{where}: {reason}")
        # str(err) must read "file:line: ...", so the attributes are set afterwards.
        err.path, err.reason = self.label, reason
        err.line = node.start_mark.line + 1 if node is not None else None
        err.key = keypath
        raise err

    def scalar(self, node: Node, keypath: str) -> object:
        """The Python value of a scalar node; lists and mappings come back as _Shape."""
        if isinstance(node, (SequenceNode, MappingNode)):
            self.is_a(node, MappingNode, keypath)  # refuses !!python/object/apply and kin
            return Shape("a list" if isinstance(node, SequenceNode) else "a mapping")
        try:
            return self.loader.construct_object(node, deep=True)
        except yaml.constructor.ConstructorError as err:
            self.fail(node, keypath, f"unsupported YAML tag {node.tag!r} ({err.problem})")
        except (ValueError, TypeError, yaml.YAMLError) as err:
            self.fail(node, keypath, f"cannot read the value {node.value!r} ({err})")

    def is_a(self, node: Node, kind: type, keypath: str) -> bool:
        """Whether node is a plain list or mapping of `kind`; !!set, !!omap and the like
        are refused, as safe_load would build types no check here expects."""
        if isinstance(node, (MappingNode, SequenceNode)) and node.tag not in (_MAP, _SEQ):
            self.fail(node, keypath, f"unsupported YAML tag {node.tag!r}")
        return isinstance(node, kind)

    def value(self, node: Node, keypath: str, name: str) -> object:
        v = self.scalar(node, keypath)
        if (name in _FLOAT_KEYS and isinstance(v, str) and node.style is None
                and _FLOAT_12.fullmatch(v)):
            v = float(v)
        if (name in _INT_KEYS and isinstance(v, str) and node.style is None
                and _FLOAT_12.fullmatch(v)):
            self.fail(node, keypath, f"expected an integer, got {v} (write the digits out, "
                      "e.g. 5_000_000)")
        try:
            v = table.check(table.BY_KEY[name], v)
        except Invalid as err:
            self.fail(node, keypath, str(err))
        if name == "material" and v is not None and v not in self.presets:
            self.fail(node, keypath, f"{show(v)} is not a material preset" + did_you_mean(v, self.presets)
                      + f"; known: {', '.join(self.presets)}")
        return v

    def entries(self, node: Node, keypath: str, what: str = "a mapping",
                _merging: tuple[int, ...] = ()) -> dict[str, tuple[Node, Node, bool]]:
        """A mapping's entries: name -> (key node, value node, explicit). Duplicate and
        non-string keys are errors; merge keys are resolved (explicit keys win, then the
        earlier merged mapping)."""
        if not self.is_a(node, MappingNode, keypath):
            self.fail(node, keypath, f"expected {what}, got {describe(self.scalar(node, keypath))}")
        explicit: dict[str, tuple[Node, Node, bool]] = {}
        inherited: dict[str, tuple[Node, Node, bool]] = {}
        for k, v in node.value:
            if k.tag == _MERGE:
                if id(v) in _merging:
                    self.fail(k, keypath, "a merge key (<<) includes the mapping itself")
                sources = v.value if isinstance(v, SequenceNode) else [v]
                for src in sources:
                    for name, (kn, vn, _) in self.entries(src, keypath, "a mapping to merge (<<)",
                                                          _merging + (id(node), id(v))).items():
                        inherited.setdefault(name, (kn, vn, False))
                continue
            if not isinstance(k, ScalarNode) or k.tag != _STR:
                shown = describe(self.scalar(k, keypath))
                self.fail(k, keypath, f"keys must be strings, got {shown} (quote it)")
            if k.value in explicit:
                first = explicit[k.value][0].start_mark.line + 1
                self.fail(k, _join(keypath, k.value), f"duplicate key (first given on line {first})")
            explicit[k.value] = (k, v, True)
        out = {**inherited, **explicit}
        # A mapping that merges one tolerance and sets the other switches kinds; only two
        # explicit ones (or two merged ones) contradict each other.
        if all(t in out for t in TOLERANCES):
            mm, rel = (out[t][2] for t in TOLERANCES)
            if mm != rel:
                del out[TOLERANCES[1] if mm else TOLERANCES[0]]
        return out

    def check_keys(self, entries: dict[str, tuple[Node, Node, bool]], allowed: Iterable[str],
                   keypath: str, elsewhere: dict[str, str] | None = None) -> None:
        allowed = tuple(allowed)
        for name, (kn, _, _) in entries.items():
            if name in allowed:
                continue
            hint = (elsewhere or {}).get(name)
            if hint:
                self.fail(kn, keypath, f"'{name}' {hint}")
            tip = did_you_mean(name, allowed) or f" (known keys: {', '.join(allowed)})"
            self.fail(kn, keypath, f"unknown key {name!r}{tip}")


def _join(keypath: str, name: str) -> str:
    return f"{keypath}.{name}" if keypath else name


def _read(path: str | os.PathLike) -> tuple[_Doc, dict[str, tuple[Node, Node, bool]], MappingNode]:
    label = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise ConfigError(f"{label}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{label}: is a directory, not a YAML config file") from None
    except OSError as err:
        raise ConfigError(f"{label}: cannot read the config file ({err.strerror or err})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b"\n") + 1
        raise ConfigError(f"{label}:{line}: not UTF-8 text (byte 0x{data[err.start]:02x})") from None
    try:
        loader = yaml.SafeLoader(text)  # the reader checks for unprintable characters here
        root = loader.get_single_node()
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"{label}:{mark.line + 1}" if mark else label
        what = err.problem or err.context or "syntax error"
        if err.problem and err.context:  # "expected a single document" + "but found another"
            what = f"{err.context}, {err.problem}" if err.problem.startswith("but ") else err.problem
        notes = [f"column {mark.column + 1}"] if mark else []
        if err.context and not what.startswith(err.context):
            started = err.context_mark
            notes.append(err.context + (f" from line {started.line + 1}" if started else ""))
        tail = f" ({'; '.join(notes)})" if notes else ""
        raise ConfigError(f"{where}: invalid YAML: {what}{tail}") from None
    except yaml.reader.ReaderError as err:
        line = text[:err.position].count("\n") + 1
        ch = err.character if isinstance(err.character, int) else ord(err.character)
        raise ConfigError(f"{label}:{line}: invalid YAML: control character U+{ch:04X} is not "
                          "allowed (quote it as an escape, e.g. \"\\x07\")") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{label}: invalid YAML: {err}") from None
    doc = _Doc(label, loader)
    if root is None:
        raise ConfigError(f"{label}: the config file is empty (expected a mapping of settings)")
    top = doc.entries(root, "", "a mapping of settings at the top level")
    return doc, top, root


def _in(section: str) -> str:
    return f"goes under '{section}:' (or in a profile)"


def _elsewhere() -> dict[str, str]:
    """Hints for the keys of the sections that are not written at the top level."""
    return {k: _in(section) for section in _MAPPED if section not in _TOP_SECTIONS
            for k in _yaml_keys(section)}


def _hints(section: str) -> dict[str, str]:
    """Hints for keys of other sections given inside `section:`."""
    out = {k: f"is a top-level key, not a {section} one" for k in TOP_KEYS}
    out.update(_elsewhere())
    return {k: v for k, v in out.items() if k not in _yaml_keys(section)}


def _settings_mapping(doc: _Doc, entries, keypath: str, allowed: tuple[str, ...],
                      elsewhere: dict[str, str]) -> dict[str, object]:
    """Checked values of a mapping of settings keys (tessellation:, a profile)."""
    doc.check_keys(entries, allowed, keypath, elsewhere)
    out: dict[str, object] = {}
    for name, (kn, vn, _) in entries.items():
        path = _join(keypath, name)
        if name == "overrides":
            out[name] = _overrides(doc, vn, path)
            continue
        if name == "viewpoints" and isinstance(vn, SequenceNode):
            doc.is_a(vn, SequenceNode, path)
            for j, n in enumerate(vn.value):  # plain lists and mappings only, no tags
                doc.is_a(n, MappingNode, f"{path}[{j}]")
                for _, sub in (n.value if isinstance(n, MappingNode) else ()):
                    doc.is_a(sub, SequenceNode, f"{path}[{j}]")
            items = []
            for j, n in enumerate(vn.value):  # an error points at the viewpoint's own line
                try:
                    items.append(checks.viewpoint(doc.loader.construct_object(n, deep=True), f"viewpoint {j + 1}"))
                except Invalid as err:
                    doc.fail(n, path, str(err))
            out[name] = tuple(items)
            continue
        if name == "lods" and isinstance(vn, SequenceNode):
            items = []
            for j, n in enumerate(vn.value):
                x = doc.scalar(n, f"{path}[{j}]")
                items.append(float(x) if isinstance(x, str) and _FLOAT_12.fullmatch(x) else x)
            try:
                out[name] = table.check(table.BY_KEY[name], items)
            except Invalid as err:
                doc.fail(vn, path, str(err))
            continue
        if name in TOLERANCES and isinstance(vn, ScalarNode) and doc.scalar(vn, path) is None:
            doc.fail(vn, path, "expected a number, got null (set the other chord tolerance "
                     "instead: it clears this one)")
        out[name] = doc.value(vn, path, name)
    if all(t in entries for t in TOLERANCES):
        second = max((entries[t][0] for t in TOLERANCES), key=lambda n: n.start_mark.index)
        first = next(t for t in TOLERANCES if entries[t][0] is not second)
        doc.fail(second, _join(keypath, second.value),
                 f"cannot be given together with {first} (line {entries[first][0].start_mark.line + 1}); "
                 "give one chord tolerance")
    return out


def _overrides(doc: _Doc, node: Node, keypath: str) -> tuple[Override, ...]:
    if isinstance(node, ScalarNode) and doc.scalar(node, keypath) is None:
        return ()
    if not doc.is_a(node, SequenceNode, keypath):
        doc.fail(node, keypath, f"expected a list of overrides, got {describe(doc.scalar(node, keypath))}")
    out: list[Override] = []
    allowed = ("match",) + table.OVERRIDE_KEYS
    for i, item in enumerate(node.value):
        path = f"{keypath}[{i}]"
        entries = doc.entries(item, path, "a mapping (match: glob, then the fields to set)")
        doc.check_keys(entries, allowed, path,
                       {"mesh_algo": "cannot be overridden per part (one mesher per run)"})
        if "match" not in entries:
            doc.fail(item, path, "missing 'match' (the part-name glob)")
        globs = _globs(doc, entries["match"][1], _join(path, "match"))
        fields = {k: v for k, v in entries.items() if k != "match"}
        if not fields:
            doc.fail(item, path, f"sets nothing; give some of {', '.join(table.OVERRIDE_KEYS)}")
        values = _settings_mapping(doc, fields, path, table.OVERRIDE_KEYS, {})
        out.extend(Override(g, tuple(values.items())) for g in globs)
    return tuple(out)


def _globs(doc: _Doc, node: Node, keypath: str) -> list[str]:
    items = node.value if doc.is_a(node, SequenceNode, keypath) else [node]
    if isinstance(node, SequenceNode) and not items:
        doc.fail(node, keypath, "expected a name glob or a list of them, got an empty list")
    out = []
    for j, n in enumerate(items):
        path = f"{keypath}[{j}]" if isinstance(node, SequenceNode) else keypath
        v = doc.scalar(n, path)
        if not isinstance(v, str) or not v:
            doc.fail(n, path, f"expected a part-name glob, got {describe(v)}")
        out.append(v)
    return out


# Preset fields by kind, for checking YAML presets (ranges where a value outside makes
# no physical sense).
_UNIT_FIELDS = ("metallic", "roughness", "transmission", "clearcoat", "clearcoat_roughness",
                "flake_coverage", "ambient", "diffuse", "sheen_roughness")


# The preset fields that name one of a few words: (the words, what one is called in messages).
_PRESET_CHOICES = {"model": (MODELS, "material model"), "cloth_pattern": (CLOTH_PATTERNS, "cloth pattern")}


def _preset_value(doc: _Doc, node: Node, path: str, name: str, base_dir: str) -> object:
    kind = PRESET_FIELDS[name]
    if name in _PRESET_CHOICES:
        allowed, noun = _PRESET_CHOICES[name]
        try:
            return choice(doc.scalar(node, path), allowed, noun)
        except Invalid as err:
            doc.fail(node, path, str(err))
    if kind.startswith("tuple[float"):  # a colour: "#rrggbb" (sRGB) or [r, g, b] (linear)
        if isinstance(node, ScalarNode):
            v = doc.scalar(node, path)
            if v is None and kind.endswith("None"):
                return None
            if not isinstance(v, str):
                doc.fail(node, path, f"expected a colour '#rrggbb' or [r, g, b], got {describe(v)}")
            try:
                return parse_color(v)
            except ValueError as err:
                doc.fail(node, path, str(err))
        if not doc.is_a(node, SequenceNode, path) or len(node.value) != 3:
            doc.fail(node, path, "expected a colour '#rrggbb' (sRGB) or [r, g, b] (linear, 0..1)")
        out = []
        for j, n in enumerate(node.value):
            v = doc.scalar(n, f"{path}[{j}]")
            try:
                out.append(number(float(v) if isinstance(v, str) and _FLOAT_12.fullmatch(v) else v,
                                   0, 1, low_open=False))
            except Invalid as err:
                doc.fail(n, f"{path}[{j}]", str(err))
        return tuple(out)
    v = doc.scalar(node, path)
    if isinstance(v, str) and node.style is None and _FLOAT_12.fullmatch(v) and "float" in kind:
        v = float(v)
    try:
        if name == "ndf_texture":
            if v is None:
                return None
            if not isinstance(v, str) or not v.strip():
                raise Invalid(f"expected the path of a PNG, got {describe(v)}")
            full = os.path.normpath(os.path.join(base_dir, os.path.expanduser(v)))
            if not os.path.isfile(full):
                raise Invalid(f"{show(v)} does not exist (resolved to {full})")
            return full
        if kind == "int":
            return count(v, 8)
        if name == "ior":
            return number(v, 1, 3, low_open=False, nullable=True)
        if name == "specular_exponent":
            return number(v, 0, 256, low_open=False)
        if name in _UNIT_FIELDS:
            return number(v, 0, 1, low_open=False)
        if name in ("ndf_sigma_t", "ndf_sigma_b"):
            return number(v, 0, 1)
        if name == "ndf_angle_deg":
            return number(v, -360, 360, low_open=False)
        if name in ("environment_scale", "specular", "emissive_strength"):
            return number(v, 0, math.inf, low_open=False, high_open=True)
        return number(v, 0, math.inf, high_open=True)
    except Invalid as err:
        doc.fail(node, path, str(err))


def _materials(doc: _Doc, node: Node, base_dir: str) -> dict[str, object]:
    """{"presets": ..., "material_rules": ..., "material": ...} from the `materials:`
    section (the keys it gives)."""
    entries = doc.entries(node, "materials")
    doc.check_keys(entries, ("material", "presets", "rules"), "materials", _hints("materials"))
    out: dict[str, object] = {}
    known = doc.presets  # the built-in presets, then the file's as they are read
    if "presets" in entries:
        user = []
        for name, (kn, vn, _) in doc.entries(entries["presets"][1], "materials.presets").items():
            path = f"materials.presets.{name}"
            fields = doc.entries(vn, path, "a mapping of preset fields")
            doc.check_keys(fields, ("base",) + tuple(PRESET_FIELDS), path)
            base = DEFAULT_PRESET
            if "base" in fields:
                base = doc.scalar(fields["base"][1], f"{path}.base")
                if base not in known:
                    doc.fail(fields["base"][1], f"{path}.base", f"{show(base)} is not a preset"
                             + did_you_mean(str(base), known) + f"; known: {', '.join(known)}")
            values = {k: _preset_value(doc, v, _join(path, k), k, base_dir)
                      for k, (_, v, _) in fields.items() if k != "base"}
            preset = derive(name, known[base], values)
            known[name] = preset
            user.append(preset)
        out["presets"] = tuple(user)
    if "rules" in entries:
        kn, vn, _ = entries["rules"]
        if not doc.is_a(vn, SequenceNode, "materials.rules") or not vn.value:
            doc.fail(vn, "materials.rules", "expected a non-empty list of rules "
                     "({name: globs, color: ..., layer: globs, preset: NAME}, a catch-all last)")
        rules = []
        for i, item in enumerate(vn.value):
            path = f"materials.rules[{i}]"
            fields = doc.entries(item, path, "a mapping (name/color/layer conditions and a preset)")
            doc.check_keys(fields, ("name", "color", "color_tolerance", "layer", "preset"), path)
            if rules and rules[-1].catch_all:
                doc.fail(item, path, f"never used: rule {i - 1} before it has no condition and matches "
                         "everything (the catch-all must be the last rule)")
            if "preset" not in fields:
                doc.fail(item, path, "missing 'preset' (the material preset this rule gives)")
            preset = doc.scalar(fields["preset"][1], f"{path}.preset")
            if preset not in known:
                doc.fail(fields["preset"][1], f"{path}.preset", f"{show(preset)} is not a preset"
                         + did_you_mean(str(preset), known) + f"; known: {', '.join(known)}")
            kw: dict[str, object] = {}
            if "name" in fields:
                kw["names"] = tuple(_globs(doc, fields["name"][1], f"{path}.name"))
            if "layer" in fields:
                kw["layers"] = tuple(_globs(doc, fields["layer"][1], f"{path}.layer"))
            if "color" in fields:
                cn = fields["color"][1]
                # One colour ("#rrggbb" or [r, g, b]) or a list of them.
                many = (isinstance(cn, SequenceNode) and cn.value
                        and (isinstance(cn.value[0], SequenceNode)
                             or isinstance(doc.scalar(cn.value[0], path), str)))
                items = cn.value if many else [cn]
                kw["colors"] = tuple(_preset_value(doc, c, f"{path}.color", "color", base_dir)
                                     for c in items)
            if "color_tolerance" in fields:
                tn = fields["color_tolerance"][1]
                try:
                    kw["color_tolerance"] = number(doc.scalar(tn, f"{path}.color_tolerance"), 0, 1,
                                                    low_open=False)
                except Invalid as err:
                    doc.fail(tn, f"{path}.color_tolerance", str(err))
            rules.append(Rule(preset, **kw))
        out["material_rules"] = tuple(rules)
    if "material" in entries:  # after the presets: it may name one of the file's
        out["material"] = doc.value(entries["material"][1], "materials.material", "material")
    return out


def _build_settings(doc: _Doc, top, profile: str | None, allowed_top: tuple[str, ...],
                    elsewhere: dict[str, str]) -> tuple[Settings, str | None]:
    """Settings from the top-level entries and the chosen profile (the caller's, else the
    file's `profile:`). Every profile is checked, chosen or not."""
    doc.check_keys(top, allowed_top, "", elsewhere)
    base: dict[str, object] = {}
    if "materials" in top:
        base.update(_materials(doc, top["materials"][1], os.path.dirname(os.path.abspath(doc.label))))
    for section in _MAPPED:
        if section not in top:
            continue
        kn, vn, _ = top[section]
        if section == "jobs" and not isinstance(vn, MappingNode):
            continue  # `jobs: 2`, the worker count, read with the top-level keys
        entries = doc.entries(vn, section)
        base = _layer(base, _settings_mapping(doc, entries, section, _yaml_keys(section), _hints(section)))
    run_wide = {k: v for k, v in top.items()
                if k in TOP_KEYS and not (k == "jobs" and isinstance(v[1], MappingNode))}
    _refuse_twice(doc, top, run_wide)
    base = _layer(base, _settings_mapping(doc, run_wide, "", TOP_KEYS, {}))

    profiles: dict[str, dict[str, object]] = {}
    profiles_key = None
    if "profiles" in top:
        profiles_key, vn, _ = top["profiles"]
        for name, (pk, pv, _) in doc.entries(vn, "profiles").items():
            path = _join("profiles", name)
            profiles[name] = _settings_mapping(doc, doc.entries(pv, path), path, PROFILE_KEYS, {})
    chosen = None
    if "profile" in top:
        pk, pv, _ = top["profile"]
        chosen = doc.scalar(pv, "profile")
        if chosen is not None and not isinstance(chosen, str):
            doc.fail(pv, "profile", f"expected a profile name or null, got {describe(chosen)}")
        if chosen is not None and chosen not in profiles:
            doc.fail(pv, "profile", _no_profile(chosen, profiles))
    if profile is not None:
        if profile not in profiles:
            doc.fail(profiles_key, "profiles" if profiles_key else "",
                     _no_profile(profile, profiles) + " (asked for by the caller)")
        chosen = profile

    try:
        for name, values in profiles.items():  # a bad combination fails tonight, not at release
            Settings.from_options(**_layer(base, values))
        settings = Settings.from_options(**_layer(base, profiles[chosen] if chosen else {}))
    except ConfigError as err:  # every field was checked with its line; this is a fallback
        raise ConfigError(f"{doc.label}: {err}") from None
    return settings, chosen


def _refuse_twice(doc: _Doc, top, run_wide) -> None:
    """A key given at the top level and inside its section is an error, not a silent pick."""
    for section in ("materials", "jobs"):
        if section not in top or not isinstance(top[section][1], MappingNode):
            continue
        for k, (kn, _, _) in doc.entries(top[section][1], section).items():
            if k in run_wide:
                doc.fail(run_wide[k][0], k, f"given twice: also under '{section}:' (line "
                         f"{kn.start_mark.line + 1}); give it once")


def _no_profile(name: object, profiles: dict) -> str:
    if not profiles:
        return f"no profile {name!r}: the file defines no profiles"
    return (f"no profile {name!r}" + did_you_mean(str(name), profiles)
            + f"; known: {', '.join(profiles)}")


def _resolve(doc: _Doc, node: Node, keypath: str, base: str) -> tuple[str, str]:
    """(the path as written, the path resolved against base)."""
    v = doc.scalar(node, keypath)
    if not isinstance(v, str) or not v.strip():
        doc.fail(node, keypath, f"expected a path, got {describe(v)}")
    return v, os.path.normpath(os.path.join(base, os.path.expanduser(v)))


def load_settings(path: str | os.PathLike, *, profile: str | None = None) -> Settings:
    """Settings from a YAML file that holds settings only: the job-file layout without
    `inputs:` and `output:`. `profile` (e.g. from --profile) wins over the file's
    `profile:`. Raises ConfigError."""
    doc, top, _ = _read(path)
    job_hint = "belongs in a job file (load_job); this file is read as settings only"
    elsewhere = _elsewhere()
    elsewhere.update(inputs=job_hint, output=job_hint)
    allowed = _SECTION_NAMES + ("profile", "profiles") + TOP_KEYS
    settings, _ = _build_settings(doc, top, profile, tuple(dict.fromkeys(allowed)), elsewhere)
    return settings


def load_job(path: str | os.PathLike, *, profile: str | None = None) -> Job:
    """A job from a YAML file; paths in it are relative to the file's directory and must
    exist (a glob must match something). `profile` (e.g. from --profile) wins over the
    file's `profile:`. Raises ConfigError, before any work."""
    doc, top, root = _read(path)
    allowed = ("inputs", "output") + _SECTION_NAMES + ("profile", "profiles") + TOP_KEYS
    settings, chosen = _build_settings(doc, top, profile, tuple(dict.fromkeys(allowed)), _elsewhere())
    base = os.path.dirname(os.path.abspath(path))
    for key in ("inputs", "output"):
        if key not in top:
            doc.fail(None, "", f"missing '{key}' (a job file names its inputs and its output)")

    kn, vn, _ = top["inputs"]
    if not doc.is_a(vn, SequenceNode, "inputs"):
        doc.fail(vn, "inputs", f"expected a list of paths, got {describe(doc.scalar(vn, 'inputs'))}")
    if not vn.value:
        doc.fail(vn, "inputs", "the list is empty; name at least one file, directory or glob")
    inputs = []
    for i, item in enumerate(vn.value):
        raw, p = _resolve(doc, item, f"inputs[{i}]", base)
        if not (expand_inputs([p]) if _has_magic(p) else os.path.exists(p)):
            what = "matches nothing" if _has_magic(p) else "does not exist"
            doc.fail(item, f"inputs[{i}]", f"{show(raw)} {what} (resolved to {p})")
        inputs.append(p)

    kn, vn, _ = top["output"]
    _, output = _resolve(doc, vn, "output", base)
    if os.path.exists(output) and not os.path.isdir(output):
        doc.fail(vn, "output", f"{output} exists and is not a directory")
    return Job(tuple(inputs), output, settings, chosen, os.fspath(path))
