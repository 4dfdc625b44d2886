site_name: btfbench
site_description: Fit, score and render reflectance models for Bidirectional Texture Functions
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

hooks:
  - docs/hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [build/api-src]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 2

# A nav entry without its page, a page left out of the nav, a broken link or anchor, a missing API object:
# each fails the strict build.
validation:
  nav:
    not_found: warn
    omitted_files: warn
  links:
    not_found: warn
    anchors: warn

nav:
  - Home: index.md
  - Guide:
      - Data sources: guide/data.md
      - Experiments and configs: guide/experiments.md
      - The viewer: guide/viewer.md
      - Texture synthesis: guide/synthesis.md
      - Scale-out on Dask: guide/dask.md
      - Adding a model: guide/plugins.md
      - Mitsuba materials: guide/mitsuba.md
  - Reference:
      - Models: reference/models.md
      - Model options: reference/model-options.md
      - Metrics: reference/metrics.md
      - Storage precisions: reference/storage.md
      - Image-space evaluation: reference/evaluation.md
      - File formats: reference/formats.md
      - Config schema: reference/config.md
      - Command line: reference/cli.md
      - Errors and exit codes: reference/exit-codes.md
      - Reliability: reference/reliability.md
      - API: reference/api.md
  - Benchmarks: benchmarks.md
  - Architecture: ARCHITECTURE.md

exclude_docs: |
  hooks.py
