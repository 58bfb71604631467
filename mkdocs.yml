site_name: jaxilc
site_description: JAX-native, differentiable SQP-based iterative learning control
repo_url: https://github.com/jaxilc/jaxilc
strict: true
exclude_docs: |
  hooks/
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - How-to guides:
      - One experiment at a time on hardware: how-to/hardware.md
      - Monte Carlo studies and sweeps: how-to/studies.md
      - Long sweeps, resumable, on a cluster: how-to/long-sweeps.md
      - Bring a Flax model: how-to/flax.md
      - Choose a solver backend: how-to/solvers.md
      - Differentiate through a run: how-to/differentiate.md
      - The policies, and when to use each: how-to/policies.md
  - Constraints that hold on the machine: robust.md
  - The method: engine.md
  - The QP solvers: solvers.md
  - Benchmarks: benchmarks.md
  - Tuning by gradient: tuning.md
  - The case study: case_study.md
  - The reproduction: reproduction.md
  - API reference: api.md
  - Developer notes: developer.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            show_root_heading: true
            members_order: source
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            heading_level: 2
hooks:
  - docs/hooks/check_docstrings.py
  - docs/hooks/rest_roles.py
extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
