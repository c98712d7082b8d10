"""Value checks for settings: each takes a value as YAML, a keyword or a flag gave it and
returns it checked and normalised, or raises `Invalid`.

In:  one Python value (from YAML, `Settings.from_options`, argparse).
Out: the value to store (ints given for floats as floats, codec names canonical, lists as
     tuples), or `Invalid` whose message names the value and why, never the key or the file
     (the caller adds those: "configs/nightly.yaml:12: tessellation.angle_deg: ...").
Units: whatever the setting's are; intervals are printed as "(0, 90]".
"""

from __future__ import annotations

import codecs
import difflib
import math
import re
from typing import Iterable


class Invalid(Exception):
    """A value failed its check; the message names the value, not the key or the file."""


class Shape:
    """Stands for a list or mapping given where a scalar belongs, so checks can name it."""

    def __init__(self, text: str):
        self.text = text


def describe(v: object) -> str:
    if isinstance(v, Shape):
        return v.text
    if isinstance(v, bool):
        return f"{'true' if v else 'false'} (a boolean)"
    if v is None:
        return "null"
    if isinstance(v, str):
        return f"the string {show(v)}"
    if isinstance(v, (int, float)):
        return show(v)
    return f"{show(v)} (a {type(v).__name__})"


def show(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    text = repr(v) if isinstance(v, (str, float)) else str(v)
    return text if len(text) <= 60 else text[:57] + "..."


def did_you_mean(word: str, known: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def interval(text: str) -> tuple[float, float, bool, bool]:
    """(low, high, low_open, high_open) of an interval written "(0, 90]" or "[1, inf)"."""
    assert text[0] in "([" and text[-1] in ")]" and text.count(",") == 1, text
    low, high = (float(x) for x in text[1:-1].split(","))
    return low, high, text[0] == "(", text[-1] == ")"


def number(v: object, low: float, high: float, low_open: bool = True, high_open: bool = False,
           nullable: bool = False) -> float | None:
    if v is None and nullable:
        return None
    if not is_number(v):
        raise Invalid(f"expected a number{' or null' if nullable else ''}, got {describe(v)}")
    f = float(v)
    above = f > low if low_open else f >= low
    below = f < high if high_open else f <= high
    if not (above and below and math.isfinite(f)):
        shown = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise Invalid(f"{show(v)} is out of range {shown}")
    return f


def count(v: object, low: int) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise Invalid(f"expected an integer, got {describe(v)}")
    if v < low:
        raise Invalid(f"{v} is out of range [{low}, inf)")
    return v


def flag(v: object) -> bool:
    if not isinstance(v, bool):
        raise Invalid(f"expected true or false, got {describe(v)}")
    return v


def choice(v: object, choices: tuple[str, ...], what: str) -> str:
    if not isinstance(v, str):
        raise Invalid(f"expected one of {', '.join(choices)}, got {describe(v)}")
    if v not in choices:
        raise Invalid(f"{show(v)} is not a {what}; use {' or '.join(map(repr, choices))}"
                      + did_you_mean(v, choices))
    return v


def preset_name(v: object) -> str:
    """A material preset's name; whether that preset exists is the settings' check (the
    user's presets count too)."""
    if not isinstance(v, str) or not v.strip():
        raise Invalid(f"expected a preset name or null, got {describe(v)}")
    return v


def lods(v: object) -> tuple[float, ...]:
    if v is None:
        return ()
    if isinstance(v, str):  # "0.5,0.1", as a command line would give it
        try:
            v = [float(x) for x in v.split(",") if x.strip()]
        except ValueError:
            raise Invalid(f"expected fractions such as 0.5,0.1, got {show(v)}") from None
    if not isinstance(v, (list, tuple)):
        raise Invalid(f"expected a list of triangle fractions such as [0.5, 0.1], got {describe(v)}")
    out = tuple(number(x, 0, 1, high_open=True) for x in v)
    if len(out) > 8:
        raise Invalid(f"{len(out)} levels; at most 8")
    if any(b >= a for a, b in zip(out, out[1:])):
        raise Invalid(f"{list(out)} must decrease: each level has fewer triangles than the one before")
    return out


# [scheme://]host:port, host a name, an IPv4 address or a bracketed IPv6 one.
_ADDRESS = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):([0-9]{1,5})")


def address(v: object) -> str:
    """A Dask scheduler address, checked for its form here so that a typo is a one-line
    error before any work, not a traceback from the client later."""
    text = v.strip() if isinstance(v, str) else None
    m = _ADDRESS.fullmatch(text) if text else None
    if m is None or not 0 < int(m.group(3)) < 65536:
        raise Invalid("expected a Dask scheduler address [scheme://]host:port such as "
                      f"'tcp://host:8786', got {describe(v)}")
    return text


def codepage(v: object) -> str:
    if is_number(v):  # `name_codepage: 1252` is the Windows code page, unquoted
        raise Invalid(f"expected a codec name, got {describe(v)} (write 'cp{v}')")
    if not isinstance(v, str):
        raise Invalid(f"expected 'auto' or a codec name, got {describe(v)}")
    if v == "auto":
        return v
    try:
        info = codecs.lookup(v)
        # codecs.lookup also finds bytes-to-bytes codecs (base64, zlib) that cannot decode
        # a name; decode() refuses them, though only for non-empty input.
        b"a".decode(info.name, errors="replace")
    except (LookupError, UnicodeError):
        raise Invalid(f"{show(v)} is not a known text codec; use 'auto' or a Python codec "
                      f"name such as 'cp1252', 'cp1251', 'shift_jis', 'gbk'") from None
    return info.name  # canonical, so 'latin-1' and 'iso8859_1' give the same key()


def _vector(v: object, what: str) -> tuple[float, float, float]:
    if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(is_number(x) for x in v)):
        raise Invalid(f"{what}: expected [x, y, z], got {describe(v)}")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise Invalid(f"{what}: {list(out)} is not finite")
    return out


def viewpoints(v: object) -> tuple:
    """The scene's own viewpoints: a list of {position: [x, y, z] (mm, the CAD frame),
    direction: [dx, dy, dz] (optional; without it the point sees all round), fov_deg
    (optional, (0, 120], default 90)}, stored as ((x, y, z), (dx, dy, dz) or None, fov)."""
    if v is None:
        return ()
    if not isinstance(v, (list, tuple)):
        raise Invalid(f"expected a list of viewpoints such as [{{position: [0, 0, 1200]}}], got {describe(v)}")
    return tuple(viewpoint(item, f"viewpoint {i + 1}") for i, item in enumerate(v))


def viewpoint(item: object, where: str) -> tuple:
    """One of `viewpoints`, checked; `where` names it in messages ("viewpoint 2")."""
    if isinstance(item, (list, tuple)) and len(item) == 3 and not is_number(item[0]):
        item = {"position": item[0], "direction": item[1], "fov_deg": item[2]}  # the stored form
    if not isinstance(item, dict):
        raise Invalid(f"{where}: expected a mapping with position (and direction, fov_deg), got {describe(item)}")
    unknown = sorted(set(item) - {"position", "direction", "fov_deg"})
    if unknown:
        raise Invalid(f"{where}: unknown key {unknown[0]!r}; use position, direction, fov_deg")
    if "position" not in item:
        raise Invalid(f"{where}: no position")
    position = _vector(item["position"], f"{where}: position")
    direction = item.get("direction")
    if direction is not None:
        direction = _vector(direction, f"{where}: direction")
        if math.hypot(*direction) == 0:
            raise Invalid(f"{where}: direction is zero")
    try:
        fov = number(item.get("fov_deg", 90.0), 0, 120, low_open=True, high_open=False)
    except Invalid as err:
        raise Invalid(f"{where}: fov_deg: {err}") from None
    return position, direction, fov


def sequence_of(v: object, kind: type) -> tuple:
    if not (isinstance(v, (list, tuple)) and all(isinstance(x, kind) for x in v)):
        raise Invalid(f"expected a sequence of {kind.__name__}, got {describe(v)}")
    return tuple(v)
