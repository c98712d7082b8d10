# Settings for a quick look at a single file (load_settings; no inputs or output here):
#
#   prep convert part.step --config configs/draft.yaml
#
# A relative tolerance, so one file suits a 20 mm clip and a 4 m body alike.
tessellation:
  chord_tolerance_rel: 1e-3   # 0.1 % of the part's bounding-box diagonal
  angle_deg: 30
  # Measuring every face costs more than the meshing itself; a draft does without.
  guarantee: false
  max_seconds: 60

# For when even a draft must hold the tolerance (prep convert ... --profile checked).
profiles:
  checked: {guarantee: true}
