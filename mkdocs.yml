# The documentation site: the Markdown pages in docs/ (which read the same on GitHub) and the
# API reference generated from the docstrings. Build: mkdocs build --strict (docs/README.md).
site_name: dualarm-qp
site_description: Whole-body QP teleoperation of two arms through the relative Jacobian
docs_dir: docs
site_dir: site
strict: true
# Links to repository files (source, presets) point to <repo_url>/blob/main/<path> (docs/hooks.py).
# The project has no public address: the default is a placeholder under .invalid (a domain that
# never resolves), and DUALARM_QP_REPO_URL sets the real one when the site is built for a hosted
# copy (docs/README.md). No "edit this page" links: the placeholder has no editor.
repo_url: !ENV [DUALARM_QP_REPO_URL, "https://dualarm-qp.invalid/repository"]
repo_name: source
edit_uri: ""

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
            # Each module is one ":::" on its API page; its docstring carries the design.
            show_root_heading: true
            docstring_options:
              warn_missing_types: false   # the types are in the signatures
            show_source: false
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true   # formatted with ruff (the docs extra has it)
            line_length: 88
            signature_crossrefs: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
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
  - Grasping: grasping.md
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
      - The model: api/system.md
      - Control: api/controller.md
      - Tasks: api/tasks.md
      - Limits: api/limits.md
      - Plants: api/plants.md
      - Transport: api/transport.md
      - Teleoperation: api/teleop.md
      - Input devices: api/devices.md
      - Sessions: api/sessions.md
      - Scenarios: api/scenario.md
      - Tools: api/tools.md
