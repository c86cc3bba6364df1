# The documentation site: `make docs` (mkdocs build --strict into site/); `make test` builds it too.
site_name: relnav
site_description: >-
  Relative attitude, position and velocity between a UAV and a moving platform from two IMUs and a monocular
  camera (the cascade and coupled observers of Bouazza et al., IFAC World Congress 2026).
copyright: relnav is MIT licensed; the paper is © 2026 its authors (CC BY-NC-ND).
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# the hook is build code, not a page
exclude_docs: |
  hooks/

hooks:
  - docs/hooks/cli_reference.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - navigation.footer
    - toc.follow
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

markdown_extensions:
  - admonition
  - attr_list
  - footnotes
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.tabbed:
      alternate_style: true

extra_css:
  - stylesheets/extra.css

# MathJax renders the paper's equations in the browser; without it the LaTeX source stays readable
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            extensions:
              - docs/hooks/griffe_sphinx_roles.py:SphinxRoles
            # the docstrings are plain text with ``literals``; google style reads their few "Args:" sections
            # and leaves the rest as prose
            docstring_style: google
            # a few "Args:" entries document several parameters on one line ("R0, xi0, v0: ...")
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true
            signature_crossrefs: false

nav:
  - Home: index.md
  - Getting started:
      - getting-started/index.md
      - Use the library: getting-started/library.md
      - Reproduce the paper: getting-started/reproduce.md
      - Estimate from your log: getting-started/estimate.md
      - Run live: getting-started/live.md
      - Land in simulation: getting-started/land.md
      - Sweep on Dask: getting-started/sweep.md
  - Concepts:
      - Frames and conventions: conventions.md
      - The observers: concepts/observers.md
  - Configuration: configuration.md
  - Guides:
      - Streaming, timing and health: streaming.md
      - Reliability: reliability.md
      - Files and the estimate pipeline: io.md
      - Flight logs: logs.md
      - Real sensors: real-sensors.md
      - IMU biases: biases.md
      - Observability monitor: excitation.md
      - Vision front end: vision.md
      - Closed-loop landing: landing.md
      - Live on the vehicle (MAVLink): live.md
      - Random scenario bank: scenario-bank.md
      - Sweeps: sweeps.md
      - EKF baseline and Cramér–Rao bound: baseline.md
  - Results:
      - Measured results: results.md
      - Robustness on random scenarios: robustness.md
      - Known limitations: limitations.md
      - Measurement notes: notes-issue4-5-measurements.md
  - Reference:
      - Command line: reference/cli.md
      - API:
          - relnav: reference/api/relnav.md
          - relnav.observers: reference/api/observers.md
          - relnav.tuning: reference/api/tuning.md
          - relnav.lie: reference/api/lie.md
          - relnav.sim: reference/api/sim.md
          - relnav.io: reference/api/io.md
          - relnav.pipeline: reference/api/pipeline.md
          - relnav.excitation: reference/api/excitation.md
          - relnav.vision: reference/api/vision.md
          - relnav.logs: reference/api/logs.md
          - relnav.landing: reference/api/landing.md
          - relnav.sweep: reference/api/sweep.md
          - relnav.live: reference/api/live.md
          - relnav.errors: reference/api/errors.md
