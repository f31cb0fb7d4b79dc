# The documentation site: the Markdown pages in docs/ (which read the same on GitHub) and the
# API reference generated from the docstrings. Build: mkdocs build --strict (docs/README.md).
site_name: dualarm-qp
site_description: Whole-body QP teleoperation of two arms through the relative Jacobian
docs_dir: docs
site_dir: site
strict: true
# repo_url: https://github.com/OWNER/dualarm-qp   # set it and source links point to GitHub

theme:
  name: mkdocs

# Not pages: the figure scripts and this site's hook.
exclude_docs: |
  *.py
  figures/*.sh

hooks:
  - docs/hooks.py

validation:
  omitted_files: warn
  not_found: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - admonition

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false   # the types are in the signatures
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2

nav:
  - Home: README.md
  - Getting started: getting-started.md
  - The library: library.md
  - Frames and equations: frames.md
  - The controller: controller.md
  - Collision avoidance: collision.md
  - Robots and presets: robots.md
  - The viewer: viewer.md
  - Scenarios: scenarios.md
  - The paper: paper.md
  - Performance: performance.md
  - Reliability: reliability.md
  - Plants: plants.md
  - Network protocol: network_protocol.md
  - Devices: devices.md
  - Recording and replay: recording.md
  - Development: development.md
  - Changelog: changelog.md
  - API reference:
      - Systems and presets: api/system.md
      - Controller: api/controller.md
      - Tasks: api/tasks.md
      - Limits: api/limits.md
      - Scenarios: api/scenario.md
      - Plants: api/plants.md
      - Teleoperation: api/teleop.md
      - Input devices: api/devices.md
      - Recording: api/recording.md
      - Errors: api/errors.md
