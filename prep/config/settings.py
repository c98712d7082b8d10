"""The settings of a conversion: one frozen `Settings` holding one frozen dataclass per
section, every value checked when it is built.

In:  values by key, as keywords (`Settings.from_options(chord_tolerance_mm=0.05,
     material="chrome")`, `settings.with_options(jobs=4)`); the keys, their types, ranges
     and defaults are `prep.config.table`'s. YAML files come in through
     `prep.config.yaml_file`, command-line flags through `prep.config.cli_flags`.
Out: `Settings` with `.tessellation`, `.healing`, `.uv`, `.materials`, `.output`, `.delivery`, `.scene`, `.jobs`
     (each field one table key of that section: `settings.tessellation.chord_tolerance_mm`,
     `settings.jobs.part_timeout_s`) and `.overrides`. Per part, `for_part(name)` applies
     the matching override, `mesh_settings(diagonal_mm)` gives the
     `prep.kernel.tessellate.MeshSettings` the tessellation stage takes and `presets_of`
     each face's material preset; `key()` is the cache key.
Units: lengths in mm, angles in degrees, times in seconds; `chord_tolerance_rel` is a
     fraction of the part's bounding-box diagonal.

A bad value is a one-line ConfigError naming the key, the same words YAML gives after its
file, line and section:

    angle_deg: 91 is out of range (0, 90]

Ints given for float keys are stored as floats, so key() does not depend on how a number
was written. Exactly one chord tolerance is set; giving one through `with_options` clears
the other.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from prep.config import checks, table
from prep.config.table import TOLERANCES
from prep.errors import ConfigError, TessellationError
from prep.materials.presets import PRESETS, Preset, Rule  # noqa: F401  (Rule: Materials' annotation)

if TYPE_CHECKING:  # prep.kernel.tessellate imports OCP, which a config check should not need
    from prep.kernel.tessellate import MeshSettings

# Bumped whenever the meaning of a field changes, so that old cache entries stop matching
# (3: the payload is nested by section; allow_partial).
_KEY_SCHEMA = 3


def check_values(values: dict[str, object], prefix: str = "") -> dict[str, object]:
    """Each value checked by its table entry; ConfigError('<prefix>key: why') for the
    first bad one."""
    out = {}
    for key, v in values.items():
        try:
            out[key] = table.check(table.BY_KEY[key], v)
        except checks.Invalid as err:
            raise ConfigError(f"{prefix}{key}: {err}") from None
    return out


def _check_section(self) -> None:
    """__post_init__ of every section class: each field checked and stored normalised."""
    keys = table.SECTION_KEYS[self.SECTION]
    for key, v in check_values({k: getattr(self, k) for k in keys}).items():
        object.__setattr__(self, key, v)


def _section_class(section: str, name: str) -> type:
    """The frozen dataclass of one section: a field per table key, in table order."""
    specs = [table.BY_KEY[k] for k in table.SECTION_KEYS[section]]
    doc = (f"The {section} settings, checked when built (prep.config.table declares them).\n\n"
           "    Attributes:\n" + "".join(f"        {s.key}: {s.help}.\n" for s in specs))
    return dataclasses.make_dataclass(
        name, [(s.key, s.type, dataclasses.field(default=s.default)) for s in specs], frozen=True,
        namespace={"SECTION": section, "__post_init__": _check_section, "__doc__": doc,
                   "__module__": __name__, "__qualname__": name})


Tessellation = _section_class("tessellation", "Tessellation")
Healing = _section_class("healing", "Healing")
UV = _section_class("uv", "UV")
Materials = _section_class("materials", "Materials")
Output = _section_class("output", "Output")
Delivery = _section_class("delivery", "Delivery")
SceneSettings = _section_class("scene", "SceneSettings")
Jobs = _section_class("jobs", "Jobs")
SECTION_CLASSES = {"tessellation": Tessellation, "healing": Healing, "uv": UV, "materials": Materials,
                   "output": Output, "delivery": Delivery, "scene": SceneSettings, "jobs": Jobs}
assert tuple(SECTION_CLASSES) == table.SECTIONS


@dataclass(frozen=True)
class Override:
    """Settings for the parts whose name matches a glob.

    Attributes:
        match: fnmatch glob (* ? [seq]) matched case-insensitively against the whole part
            name, e.g. "rim*" matches "Rim_FL" but not "front_rim".
        fields: (key, value) pairs, keys from table.OVERRIDE_KEYS, at most one of the two
            chord tolerances; kept in table order so equal overrides compare equal.
    """

    match: str
    fields: tuple[tuple[str, object], ...]

    def __post_init__(self):
        if not isinstance(self.match, str) or not self.match:
            raise ConfigError(f"override match: expected a name glob, got {checks.describe(self.match)}")
        given = dict(self.fields)
        if len(given) != len(self.fields):
            raise ConfigError(f"override {self.match!r}: a field is given twice")
        unknown = sorted(set(given) - set(table.OVERRIDE_KEYS))
        if unknown:
            raise ConfigError(f"override {self.match!r}: cannot set {unknown[0]!r}; "
                              f"overrides set only {', '.join(table.OVERRIDE_KEYS)}")
        if not given:
            raise ConfigError(f"override {self.match!r}: sets no field")
        if all(t in given for t in TOLERANCES):
            raise ConfigError(f"override {self.match!r}: give only one of {' and '.join(TOLERANCES)}")
        checked = check_values(given, f"override {self.match!r}: ")
        object.__setattr__(self, "fields",
                           tuple((k, checked[k]) for k in table.OVERRIDE_KEYS if k in checked))

    def matches(self, name: str) -> bool:
        return fnmatch.fnmatchcase(name.casefold(), self.match.casefold())


@dataclass(frozen=True)
class Settings:
    """Everything a conversion run is told, one typed object.

    Attributes:
        tessellation, healing, uv, materials, output, delivery, scene, jobs: one frozen section each; their
            fields, types, ranges and defaults are prep.config.table's (README.md's
            "Settings" table), e.g. `settings.tessellation.angle_deg`.
        overrides: per-part settings; the first whose glob matches a part's name wins
            (`for_part`).

    Build one with `Settings.from_options(**keys)` (or `Settings()` for the defaults);
    keys are unique over all sections, so flat keywords say which field they set.
    """

    tessellation: Tessellation = dataclasses.field(default_factory=Tessellation)
    healing: Healing = dataclasses.field(default_factory=Healing)
    uv: UV = dataclasses.field(default_factory=UV)
    materials: Materials = dataclasses.field(default_factory=Materials)
    output: Output = dataclasses.field(default_factory=Output)
    delivery: Delivery = dataclasses.field(default_factory=Delivery)
    scene: SceneSettings = dataclasses.field(default_factory=SceneSettings)
    jobs: Jobs = dataclasses.field(default_factory=Jobs)
    overrides: tuple[Override, ...] = ()

    def __post_init__(self):
        for name, kind in SECTION_CLASSES.items():
            v = getattr(self, name)
            if not isinstance(v, kind):  # Settings(jobs=2): a caller's mistake, not the user's
                raise TypeError(f"Settings.{name}: expected a {kind.__name__}, got {checks.describe(v)} "
                                f"(Settings.from_options({name}=...) takes keys)")
        overrides = tuple(self.overrides) if isinstance(self.overrides, (list, tuple)) else None
        if overrides is None or not all(isinstance(o, Override) for o in overrides):
            raise ConfigError("overrides: expected a sequence of Override, got "
                              f"{checks.describe(self.overrides)}")
        object.__setattr__(self, "overrides", overrides)
        mm, rel = (getattr(self.tessellation, t) for t in TOLERANCES)
        if mm is not None and rel is not None:
            raise ConfigError("give only one of chord_tolerance_mm and chord_tolerance_rel "
                              "(setting one with from_options or with_options clears the other)")
        if mm is None and rel is None:
            raise ConfigError("no chord tolerance: set chord_tolerance_mm or chord_tolerance_rel")
        known = self.preset_table()
        asked = [("material", self.materials.material)] + [
            (f"override {o.match!r}: material", dict(o.fields).get("material")) for o in overrides] + [
            (f"material rule {i + 1}: preset", r.preset) for i, r in enumerate(self.materials.material_rules)]
        for where, name in asked:
            if name is not None and name not in known:
                raise ConfigError(f"{where}: {checks.show(name)} is not a material preset"
                                  + checks.did_you_mean(name, known) + f"; known: {', '.join(known)}")

    @classmethod
    def from_options(cls, **options: object) -> Settings:
        """The defaults with `options` (table keys, and `overrides`) set; see with_options."""
        return cls().with_options(**options)

    def with_options(self, **options: object) -> Settings:
        """These settings with `options` set: keyword = table key (flat: chord_tolerance_mm,
        material, jobs, ...) or `overrides`. Values are checked like YAML values (one-line
        ConfigError naming the key); an unknown key is a ConfigError too. Giving one chord
        tolerance clears the other; giving both (neither None) is an error."""
        for key in options:
            if key not in table.BY_KEY and key != "overrides":
                raise ConfigError(f"unknown key {key!r}"
                                  + (checks.did_you_mean(key, list(table.BY_KEY) + ["overrides"])
                                     or " (the keys are prep.config.table's)"))
        given = dict(options)
        for a, b in (TOLERANCES, TOLERANCES[::-1]):
            if a in options and b not in options:
                given[b] = None
        changes: dict[str, object] = {}
        for section, keys in table.SECTION_KEYS.items():
            own = {k: v for k, v in given.items() if k in keys}
            if own:
                changes[section] = dataclasses.replace(getattr(self, section), **own)
        if "overrides" in given:
            changes["overrides"] = given["overrides"]
        return dataclasses.replace(self, **changes) if changes else self

    def options(self) -> dict[str, object]:
        """Every key and its value, flat (`Settings.from_options(**s.options()) == s`)."""
        out = {s.key: getattr(getattr(self, s.section), s.key) for s in table.TABLE}
        out["overrides"] = self.overrides
        return out

    def as_dict(self) -> dict[str, object]:
        """options() as plain data for JSON (the report): overrides, material rules and
        presets as dicts."""
        out = self.options()
        for key in ("overrides", "material_rules", "presets"):
            out[key] = [dataclasses.asdict(x) for x in out[key]]
        return out

    def preset_table(self) -> dict[str, Preset]:
        """Every preset by name: the built-in ones, then the user's over them."""
        out = dict(PRESETS)
        out.update({p.name: p for p in self.materials.presets})
        return out

    def presets_of(self, names: tuple[str, ...], face_rgb: list, face_layers: list) -> list[Preset]:
        """The preset of each face of a part (call on for_part()'s result): `material`
        when set, else the first matching rule (`prep.materials.presets.assign`)."""
        from prep.materials.presets import assign

        known = self.preset_table()
        if self.materials.material is not None:
            return [known[self.materials.material]] * len(face_rgb)
        return [known[n] for n in assign(self.materials.material_rules, names, face_rgb, face_layers)]

    def for_part(self, name: str) -> Settings:
        """The settings for the part called `name`: the first override whose glob matches
        applied. The result carries no overrides (it is resolved), so its key() depends
        only on what applies to this part."""
        for ov in self.overrides:
            if ov.matches(name):
                return self.with_options(**dict(ov.fields), overrides=())
        return dataclasses.replace(self, overrides=())

    def mesh_settings(self, diagonal_mm: float) -> MeshSettings:
        """The tessellation stage's settings for a part whose bounding-box diagonal is
        `diagonal_mm` (only used to resolve chord_tolerance_rel). Call on for_part()'s
        result: overrides are not looked at here. Raises TessellationError when a
        relative tolerance meets a part of zero (or unknown) size."""
        from prep.kernel.tessellate import MeshSettings

        t = self.tessellation
        tol = t.chord_tolerance_mm
        if t.chord_tolerance_rel is not None:
            if not (math.isfinite(diagonal_mm) and diagonal_mm > 0):
                raise TessellationError(
                    f"part has zero size (bounding-box diagonal {diagonal_mm:g} mm), so the relative "
                    f"chord tolerance {t.chord_tolerance_rel:g} gives no length; use chord_tolerance_mm")
            tol = t.chord_tolerance_rel * diagonal_mm
        return MeshSettings(chord_tolerance_mm=tol, angle_deg=t.angle_deg, angle_interior_deg=t.angle_interior_deg,
                            max_edge_length_mm=t.max_edge_length_mm, guarantee=t.guarantee,
                            max_triangles=t.max_triangles, max_seconds=t.max_seconds,
                            algo=t.mesh_algo, optimize=t.optimize, ideal=t.ideal)

    def key(self) -> str:
        """sha256 hex of the settings that can change what is written, for a cache: equal
        settings give equal keys in every process and on every platform. Run-only keys
        (table `run_only`: how many files run at once, and where) are left out: they
        change no output byte."""
        payload: dict[str, Any] = {"schema": _KEY_SCHEMA}
        for s in table.TABLE:
            if s.run_only:
                continue
            v = getattr(getattr(self, s.section), s.key)
            if s.key in ("material_rules", "presets"):
                v = [dataclasses.asdict(x) for x in v]
            payload.setdefault(s.section, {})[s.key] = v
        # Order is kept: the first match wins, so it is part of the meaning.
        payload["overrides"] = [[o.match, dict(o.fields)] for o in self.overrides]
        # json writes floats with repr() (shortest round-trip form): the text is stable.
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()
