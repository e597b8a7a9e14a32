site_name: hapjax
site_description: Differentiable, batched analysis of the fixed-Jacobian forward-kinematics estimator of parallel haptic interfaces, in JAX
repo_name: hapjax
docs_dir: docs
site_dir: site
strict: true

nav:
  - Home: index.md
  - Theory: theory.md
  - Certified bounds: certified.md
  - Workspace-wide refresh: workspace.md
  - Mechanisms:
      - The protocol: mechanisms.md
      - Stylus (5-DOF): stylus.md
      - Gough–Stewart 6-6: gough_stewart.md
      - Rotary delta: delta.md
  - Convergence maps: maps.md
  - Design: design.md
  - Nominal tables: tables.md
  - Performance: performance.md
  - API reference: api.md

theme:
  name: material
  features:
    - navigation.sections
    - toc.follow
    - content.code.copy

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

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
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_root_toc_entry: true
            show_symbol_type_heading: true
            heading_level: 3
            members_order: source
            show_submodules: false
            show_signature_annotations: false
            separate_signature: false
            merge_init_into_class: true
            filters: ["!^_"]
