"""Settings: one typed, frozen object, from YAML files, keywords and command-line flags.

    table.py      the declarations: one record per setting (key, section, type, default,
                  range, help, flag, per part, run only); README.md's table comes from it
    checks.py     the value checks the table's records use
    settings.py   Settings, its frozen section dataclasses and Override
    yaml_file.py  YAML job and settings files (load_job, load_settings, Job)
    cli_flags.py  argparse flags from the table, and parsed flags applied (apply_cli)

Nothing is imported here, so that `python -m prep.config.table` runs the module once.
"""
