# The docs site: `make docs` builds it into build/site/ with `mkdocs build --strict` (a warning is an error).
# The stage reference (reference/) is generated from the tasks' pydantic models by docs/hooks.py at
# build time, and the hook adds every docs/design/*.md that the nav below does not name.
site_name: ctflow
site_description: X-ray CT data to finite-element models, as a content-hashed dask workflow
docs_dir: docs
site_dir: build/site   # build/ is ignored by git
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
hooks:
  - docs/hooks.py
exclude_docs: |
  *.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
nav:
  - Home: index.md
  - User guide:
      - guide/index.md
      - Your own scan: guide/your-scan.md
      - The workflow file: guide/workflow-file.md
      - The command line: guide/commands.md
      - "The cut-off sweep": guide/sweep.md
      - Manual corrections: guide/corrections.md
      - Clusters and object storage: guide/clusters.md
      - Results in napari and ParaView: guide/viewing.md
  - Stage reference: []
  - Design notes:
      - design/index.md
      - The engine: design/engine.md
      - simulate: design/simulate.md
      - load and real scans: design/load.md
      - preprocess: design/preprocess.md
      - reconstruct: design/reconstruct.md
      - segment: design/segment.md
      - surface: design/surface.md
      - hexmesh: design/hexmesh.md
      - fem: design/fem.md
      - Out-of-core volumes: design/scale.md
      - What libraries already do: design/libraries.md
  - Benchmarks:
      - benchmarks/index.md
      - Engine: benchmarks/engine.md
      - Reconstruction: benchmarks/recon.md
      - Rotation centre: benchmarks/center.md
      - Rings: benchmarks/rings.md
      - Half acquisition: benchmarks/halfacq.md
      - Segmentation: benchmarks/segment.md
      - Segmentation generality: benchmarks/segment_generality.md
      - Scale: benchmarks/scale.md
      - Simulation: benchmarks/simulate.md
