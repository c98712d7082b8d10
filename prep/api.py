"""The library: `prep.convert(source, config=None, **options) -> Conversion`.

In:  a STEP/IGES path; settings as a YAML file (`prep.config.yaml_file.load_settings`) or a
     `prep.Settings`, and/or the YAML keys as keyword arguments (`chord_tolerance_mm=0.05`,
     `material="chrome"`), which go over the config.
Out: a `Conversion`: its `scene` (`prep.mesh.part.Scene`: the parts, their placements and
     materials, in mm), its `report` (`prep.report.records.FileReport`, whose `to_dict()` is
     the file's entry in report.json) and `save(path)`, which writes the glTF: the same
     bytes `prep batch` writes with the same settings.
Units: mm in the scene and the report, seconds, bytes.

The same stages as `prep batch` (`prep.pipeline.convert_scene`), in this process: no
worker, no cache, no file written until `save`. Bad data raises a `PrepError` naming the
file (the batch instead records a failed entry and goes on); a bad option raises a one-line
`ConfigError`.

    conversion = prep.convert("sample_cad/rim.step", chord_tolerance_mm=0.1)
    print(conversion.report.max_deviation_mm, conversion.report.triangles)
    conversion.save("rim.glb")
"""

from __future__ import annotations

import os
from pathlib import Path

from prep.errors import PrepError


def convert(source: str | os.PathLike, config=None, **options) -> Conversion:
    """Convert one CAD file in this process; nothing is written (see `Conversion.save`).

    `config`: None (the defaults), a YAML settings file's path, or a `prep.Settings`.
    `options`: settings keys (the YAML keys, flat: `chord_tolerance_mm`, `angle_deg`,
    `material`, `lods`, ...) set over the config. Raises ConfigError for a bad option or
    config, and a PrepError naming the file for a file prep cannot convert."""
    from prep.pipeline import convert_scene

    settings = with_options(_base_settings(config), options)
    src = os.fspath(source)
    try:
        scene, report = convert_scene(src, settings)
    except PrepError as err:
        if err.path:
            raise
        raise type(err)(err.reason, src) from err  # the message names the file, as the batch's does
    return Conversion(scene, report, settings)


class Conversion:
    """One converted file, in memory.

    Attributes:
        scene: the `prep.mesh.part.Scene` (parts in mm, the assembly's nodes, materials).
        report: the `prep.report.records.FileReport`. Before `save` its output, bytes and
            seconds_by_stage.write are None and its seconds leave writing out; after
            `save(path)` it carries them, so its `to_dict()` is the entry `prep batch`
            writes into report.json (timings aside).
        settings: the `prep.Settings` it was converted with.
    """

    def __init__(self, scene, report, settings):
        self.scene = scene
        self.settings = settings
        self._converted = report  # before any save: each save adds its own write to this
        self.report = report

    def save(self, path: str | os.PathLike):
        """Write the glTF atomically: a .gltf path gets JSON plus a .bin beside it, a .glb
        path (or any other) one binary file, as settings' gltf_format says for other
        suffixes. Returns (and keeps as `report`) the report with the output's path,
        byte counts and write time."""
        from prep.pipeline import write_output

        out = os.fspath(path)
        suffix = Path(out).suffix.lower()
        fmt = {".glb": "glb", ".gltf": "gltf"}.get(suffix, self.settings.output.gltf_format)
        self.report = write_output(self.scene, self._converted, out, fmt)
        return self.report

    def __repr__(self) -> str:
        r = self.report
        return (f"Conversion({r.source!r}: {len(self.scene.parts)} parts, {r.triangles} triangles, "
                f"max deviation {r.max_deviation_mm:.4g} mm, {r.guarantee}"
                + (f", saved to {r.output!r}" if r.output else "") + ")")


def _base_settings(config):
    """The settings `config` names (see `convert`)."""
    from prep.config.settings import Settings

    if config is None:
        return Settings()
    if isinstance(config, Settings):
        return config
    if isinstance(config, (str, os.PathLike)):
        from prep.config.yaml_file import load_settings

        return load_settings(config)
    from prep.errors import ConfigError

    raise ConfigError(f"config: expected a YAML file's path or a prep.Settings, got a {type(config).__name__}")


def with_options(settings, options: dict):
    """`settings` with the flat keyword options set: the one place the library turns
    keywords into settings (ConfigError, one line, for an unknown key or a bad value)."""
    return settings.with_options(**options)


__all__ = ["Conversion", "convert", "with_options"]
