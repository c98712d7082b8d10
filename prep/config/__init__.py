"""Settings: one typed, frozen object, from YAML files and command-line flags.
"""
