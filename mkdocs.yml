# The documentation site: `.venv/bin/mkdocs build --strict --site-dir site` (what CI runs, `.ci/run`) or
# `.venv/bin/mkdocs serve` (preview). Do not add -q to the build: it silences the warnings that --strict counts.
# The pages in docs/ stay plain Markdown that reads on GitHub too: relative links between pages, images in docs/img.
site_name: rfac-gym
site_description: >-
  A Gymnasium two-link arm with the regressor-free adaptive controller, classic adaptive baselines,
  model identification and residual RL
docs_dir: docs
site_dir: site  # gitignored

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

# Not published: the helper scripts next to the pages (run from the repository root) and the build hooks.
exclude_docs: |
  *.sh
  *.py

nav:
  - Home: index.md
  - Environment: environment.md
  - Controllers: controllers.md
  - Results: results.md
  - A fair verdict: verdict.md
  - Robustness margins: robustness.md
  - Model identification: identification.md
  - Identify your arm: identify-your-arm.md
  - Residual RL: residual-rl.md
  - Sweeps: sweeps.md
  - Command line: cli.md
  - Bring your own controller: plugins.md
  - API reference:
      - api/index.md
      - Controllers: api/policies.md
      - Registry and checks: api/registry.md
      - Environment: api/environment.md
      - Evaluation: api/evaluation.md

# Links from a page to a repository file outside docs/ (../CONTRIBUTING.md) stay valid on GitHub; on the site they
# become their text when the file exists (docs/site_hooks.py), and fail the build when it does not.
hooks:
  - docs/site_hooks.py

# Under --strict every warning fails the build: a link to a missing page or file, a missing anchor on a linked
# page, a page of docs/ left out of the nav (add a new page to `nav` above).
validation:
  omitted_files: warn
  not_found: warn
  anchors: warn
  absolute_links: warn
  unrecognized_links: warn

markdown_extensions:
  - abbr
  - admonition
  - attr_list
  - def_list
  - footnotes
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # The docstrings' reST roles (:class:`X`) and simple tables as cross-references and Markdown tables,
            # and `#:` comments above attributes as their docstrings.
            extensions:
              - docs/site_hooks.py:RstCompat
            docstring_style: google
            docstring_options:
              # Several arguments documented on one line ("kp, kv, ki: gains ...") and keywords documented in
              # a class docstring are intended; do not warn about them.
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            # Public members, and the hooks a controller implements (policies.base.Controller._act, ...).
            filters:
              - "!^_[^_]"
              - "^_(allocate|start|act|error|saturate|bind_per_env)$"
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            members_order: source
            show_if_no_docstring: false
            heading_level: 2
