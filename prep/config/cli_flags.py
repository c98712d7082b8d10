"""Command-line flags for the settings, made from the table: the argparse arguments, and
parsed arguments applied over a `Settings`.

In:  an argparse parser (`add_flags`); the parsed arguments (`from_args`) or values by
     key (`apply_cli`), over the `Settings` from the defaults or a YAML file.
Out: the parser with one argument per table entry that has flags (dest: the key; default
     None, which means "not given"); the `Settings` with the given values applied.
Units: the keys' own (prep.config.table): --tolerance MM, --part-timeout S, ...

A flag is the user's last word: it wins over the file, and it strips its key from the
per-part overrides too. Errors are one line naming the flag the user typed:

    --angle: 120 is out of range (0, 90]
"""

from __future__ import annotations

import argparse

from prep.config import table
from prep.config.checks import Invalid
from prep.config.settings import Override, Settings
from prep.config.table import TOLERANCES, Setting
from prep.errors import ConfigError

FLAGGED = tuple(s for s in table.TABLE if s.flags)


def flag_of(key: str) -> str:
    """The flag that sets `key` (its long name), or the key itself where none does."""
    flags = table.BY_KEY[key].flags
    return flags[0] if flags else key


def help_text(setting: Setting) -> str:
    """--help for a setting's flag: the table's help, the range and the default."""
    default = table.default_text(setting)
    if setting.type == "bool":
        text = f"{setting.help} (the flag sets {setting.key}: {table.yaml_text(not setting.default)})"
    elif setting.type in ("float", "float | None", "int"):
        text = f"{setting.help}; in {setting.range}, default {default}"
    else:
        text = f"{setting.help}; default {default}"
    return text.replace("%", "%%")  # argparse formats help with %


def add_flags(parser: argparse.ArgumentParser) -> None:
    """One argument per flagged setting, in table order."""
    for s in FLAGGED:
        kw: dict[str, object] = {"dest": s.key, "default": None, "help": help_text(s)}
        if s.type == "bool":
            parser.add_argument(*s.flags, action="store_const", const=not s.default, **kw)
            continue
        if s.choices:
            kw["choices"] = s.choices
        else:
            kw["metavar"] = s.metavar
        if s.type.startswith("float"):
            kw["type"] = float
        elif s.type.startswith("int"):
            kw["type"] = int
        parser.add_argument(*s.flags, **kw)


def from_args(settings: Settings, args: argparse.Namespace) -> Settings:
    """`settings` with the flags given in `args` (from a parser add_flags made) applied."""
    return apply_cli(settings, **{s.key: getattr(args, s.key) for s in FLAGGED})


def apply_cli(settings: Settings, /, **values: object) -> Settings:
    """`settings` with `values` (keyword = table key) applied as command-line values; None
    values are ignored (an argparse default of None means "not given").

    Values are checked like YAML values; errors name the flag ("--angle: 120 is out of
    range (0, 90]"), or the key where no flag sets it. Giving one chord tolerance clears
    the other; giving both is an error. A value also removes its key from the overrides
    (the flag wins for every part)."""
    unknown = sorted(set(values) - set(table.BY_KEY))
    if unknown:  # a CLI wiring mistake, not a user error
        raise TypeError(f"apply_cli() got unexpected settings {', '.join(unknown)}")
    given = {k: v for k, v in values.items() if v is not None}
    if not given:
        return settings
    if all(t in given for t in TOLERANCES):
        raise ConfigError(f"{flag_of(TOLERANCES[0])} and {flag_of(TOLERANCES[1])}: give only one")
    checked = {}
    for key, v in given.items():
        try:
            checked[key] = table.check(table.BY_KEY[key], v)
        except Invalid as err:
            raise ConfigError(f"{flag_of(key)}: {err}") from None
    stripped = set(given) | (set(TOLERANCES) if set(given) & set(TOLERANCES) else set())
    overrides = []
    for ov in settings.overrides:
        kept = tuple((k, v) for k, v in ov.fields if k not in stripped)
        if kept:
            overrides.append(Override(ov.match, kept))
    try:
        return settings.with_options(**checked, overrides=tuple(overrides))
    except ConfigError as err:
        # A check across keys (a --material that names no preset) names the key: say the flag.
        key, sep, why = str(err).partition(": ")
        if sep and key in given:
            raise ConfigError(f"{flag_of(key)}: {why}") from None
        raise
