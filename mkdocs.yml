# The documentation site: `make docs` (or `.venv/bin/python -m mkdocs build --strict`) builds it into
# site/; tests/test_docs_site.py builds it too. Strict: every warning -- a broken link, a missing
# anchor, an unresolved cross-reference, a docstring griffe cannot match to its signature -- fails.
site_name: filterkit
site_description: Classical and learned Bayesian filters as interchangeable parts, in batched, differentiable PyTorch
repo_name: filterkit
docs_dir: docs
site_dir: site
strict: true

# Notebooks live in notebooks/ (where the test suite executes them); the hook adds every
# notebooks/*.ipynb to the site (under notebooks/) and to the Tutorials section of the nav.
hooks:
  - mkdocs_hooks.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Swapping gains: swapping-gains.md
  - Learned gains side by side: learned-gains.md
  - Bring your own data: data-format.md
  - Training: training.md
  - Smoothing and fitting: smoothing.md
  - Soft robot: softrobot.md
  - Results: results.md
  - Performance:
      - Classical filters: performance.md
      - α-MDF and learned filters: performance-amdf.md
  - Tutorials: []  # filled by mkdocs_hooks.py from notebooks/*.ipynb
  # Core first (the filter and its parts), then the learned side, alpha-MDF, the applications.
  - API reference:
      - Overview: api/index.md
      - Core:
          - filterkit.filter: api/filter.md
          - filterkit.beliefs: api/beliefs.md
          - filterkit.models: api/models.md
          - filterkit.prediction: api/prediction.md
          - filterkit.updates: api/updates.md
          - filterkit.manifold: api/manifold.md
          - filterkit.result: api/result.md
          - filterkit.smoothing: api/smoothing.md
          - filterkit.metrics: api/metrics.md
          - filterkit.classical: api/classical.md
          - filterkit.tasks: api/tasks.md
          - filterkit.data: api/data.md
      - Learned filters:
          - filterkit.learned: api/learned.md
          - filterkit.training: api/training.md
          - filterkit.differentiable: api/differentiable.md
          - filterkit.protocol: api/protocol.md
          - filterkit.comparison: api/comparison.md
      - α-MDF:
          - filterkit.amdf: api/amdf.md
      - Applications:
          - filterkit.apps.broad: api/broad.md

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  # Equations: $...$ and $$...$$ in LaTeX, typeset by MathJax in the reader's browser (the build
  # itself fetches nothing); docs/js/mathjax.js configures it.
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - js/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocs-jupyter:
      # The test suite executes the notebooks (pytest --nbmake notebooks/) and builds the site
      # without executing them, to stay fast; `make docs` sets FILTERKIT_DOCS_EXECUTE=true, so
      # the published tutorials show their outputs and figures, and a failing cell fails the build.
      execute: !ENV [FILTERKIT_DOCS_EXECUTE, false]
      allow_errors: false
      include: ["*.ipynb"]
      include_source: true
      ignore_h1_titles: false
      cache: false  # no .cache/ in the repository
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            extensions:
              - mkdocs_hooks.py:SphinxRoles
            show_root_heading: false
            show_root_toc_entry: false
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_symbol_type_heading: true
            show_symbol_type_toc: true
