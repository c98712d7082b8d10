# The nightly conversion: every CAD file in sample_cad/ to glTF in out/.
# Schema and precedence: README.md's "Settings" table (generated from prep/config/table.py)
# and the docstring of prep/config/yaml_file.py. Paths are relative to this file, so the job
# runs the same from any working directory.
#
#   prep nightly configs/nightly.yaml                   # the default profile (review)
#   prep nightly configs/nightly.yaml --profile final   # a release build

inputs: [../sample_cad]
output: ../out

# review is the default because it is what designers look at every morning; draft is for
# checking that the pipeline runs at all, final for what leaves the house.
profile: review
profiles:
  draft:  {chord_tolerance_mm: 0.5, angle_deg: 30}
  review: {chord_tolerance_mm: 0.1, angle_deg: 20}
  final:
    chord_tolerance_mm: 0.02
    angle_deg: 10
    compress: meshopt
    # A profile's overrides replace the top-level list. Without this, the rim's 0.05 mm
    # below would be looser than final's 0.02 mm: highlights on a rim are the first thing
    # reviewers notice, so rims stay tighter than the rest in every profile.
    overrides:
      - match: [rim*, felge*, wheel*]
        chord_tolerance_mm: 0.01
      - match: [body*, karosserie*, lack*, paint*]
        chord_tolerance_mm: 0.2
        max_edge_length_mm: null

tessellation:
  # Measured and refined per face: the tolerance is what the file gets, not a hint.
  guarantee: true
  # Per part: a request predicted to need more fails with a suggested tolerance instead
  # of exhausting the CI machine's memory.
  max_triangles: 5000000
  max_seconds: 300
  mesh_algo: delabella   # measured faster than watson on the samples

healing:
  # Designers' surface models arrive as loose patches; sewing makes coincident edges one
  # edge, meshed once, so no crack opens there. null: derived per part from its size and
  # the file's own tolerance (prep/kernel/sew.py, default_sewing_tolerance).
  sew: true
  sewing_tolerance_mm: null
  # Sewing time grows faster than the face count: bound it, and report parts that hit it.
  sew_max_faces: 20000
  sew_max_seconds: 120
  # After meshing: zip T-junctions, close gaps within the sewing tolerance, weld vertices.
  weld: true
  # Faces meeting at more than this keep split normals (hard edge); below, one normal.
  crease_deg: 30

uv:
  # Only parts whose material samples a texture get UVs and tangents.
  uv_mode: null          # the material's choice (prep/materials/presets.py)
  mm_per_repeat: 100     # one texture repeat per 100 mm on every part
  atlas_resolution: 1024
  atlas_padding: 2
  atlas_max_cost: 2      # xatlas's default; lower gives more, flatter charts
  uv_max_seconds: 60     # xatlas bound per part; past it, surface UVs (reported)

# Matched against part (prototype) names, case-insensitively; the first match wins, and a
# glob must match the whole name ("rim*" takes rim_FL, not front_rim).
overrides:
  # Polished rims show every facet in reflections.
  - match: [rim*, felge*, wheel*]
    chord_tolerance_mm: 0.05
  # Large painted panels: at the base tolerance they would eat most of the triangle
  # budget, and their curvature is gentle enough that 0.2 mm does not show.
  - match: [body*, karosserie*, lack*, paint*]
    chord_tolerance_mm: 0.2
    max_edge_length_mm: null

# Which material each face gets (prep/materials/presets.py has the presets: brushed_aluminium,
# metallic_paint, chrome, plastic, glass, rubber, plain). The first rule that matches
# wins; a rule's conditions (name, color, layer) must all hold. Names are globs against the
# part's name and the names of the nodes that place it, case-insensitive; colours are the
# CAD colour as sRGB '#rrggbb'; layers are the CAD layers (IGES levels by number).
materials:
  presets:
    # Your own: any preset field over a base preset (see prep/materials/presets.py, Preset).
    tyre_rubber: {base: rubber, roughness: 0.85}
  rules:
    # Rims are brushed aluminium: the NDF shader, tangents along the turning direction.
    - {name: ["*rim*", "*felge*", "*wheel*"], preset: brushed_aluminium}
    # Paint: clear coat, flakes (an xatlas atlas and MikkTSpace tangents for them).
    - {name: ["*body*", "*paint*", "*lack*", "*karosserie*"], preset: metallic_paint}
    - {name: ["*tyre*", "*tire*", "*reifen*"], preset: tyre_rubber}
    - {layer: ["*glas*", "*window*"], preset: glass}
    # The catch-all ends the list: a plain PBR material in the CAD colour.
    - {preset: plain}

# null: the rules decide; a preset name here gives every part that material.
material: null
# glb: one binary file per part; gltf: JSON plus a .bin beside it.
gltf_format: glb
# Coarser levels of detail per part (MSFT_lod), as fractions of the full triangle count;
# each level's measured Hausdorff error is in the report. [] writes none.
lods: [0.5, 0.1]
# Preview pictures of every output (out/previews/), shown in out/report.html.
preview_images: true
preview_width: 640
preview_height: 480
report_html: true
# Unchanged inputs are not converted again (out/.prep-cache); --force rebuilds.
cache: true
# local: `jobs` processes here; dask: a Dask cluster (scheduler: tcp://host:8786).
executor: local
scheduler: null
# Per worker process; a file needing more fails alone. null: no limit.
memory_limit_mb: null
# OCCT already meshes each part with parallel threads and CI has 2 cores: more parts at
# once would only oversubscribe them.
jobs: 1
# OCCT can hang on bad data: a file still running after this long is killed and reported.
part_timeout_s: 900
# Every file written goes through the Khronos glTF-Validator; its counts are in the report.
validate_gltf: true

delivery:
  # Integer vertex data (KHR_mesh_quantization) inside each part's tolerance: the report's
  # deviation is of the file as written. Compression (meshopt) makes the files about a
  # third of that again, but then only viewers with EXT_meshopt_compression read them
  # (three.js with its decoder, Babylon.js); final, which leaves the house, turns it on.
  quantize: true
  compress: none
