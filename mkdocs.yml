# The documentation site: `mkdocs build --strict` (tests/test_docs.py runs it; tools: the `docs` extra, also in `dev`).
site_name: anticipatory
site_description: Learning and optimization of anticipatory feedback controllers for robot manipulation
docs_dir: docs
site_dir: build/site  # build/ is git-ignored
strict: true
theme:
  name: mkdocs
  navigation_depth: 3
# docs/results holds the raw data of the studies: the figures are used by the pages, the session folders
# and chunk files are data only (not copied into the site).
exclude_docs: |
  results/ik_humanoid_chunks/
  results/pouring_active_3d_sessions/
  results/pouring_active_1d_sessions/
  results/*.md
  results/*.txt
  hooks.py
  griffe_fallback.py
  numbers.py
  tables.py
  thesis_values.json
not_in_nav: |
  results/
hooks:
  - docs/hooks.py
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - attr_list
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # `paths` is set by docs/hooks.py: `anticipatory` has no folder of its own (package-dir maps
          # lfd/ control/ experiments/ onto it), so the hook lays out a namespace tree of links for griffe.
          options:
            extensions:
              - docs/griffe_fallback.py:PlainWhenUnparsable
            docstring_style: google
            # The docstrings are written for readers (several names per entry, shapes inline), not for one
            # parser's grammar: rendered as Google style without griffe's per-entry grammar warnings.
            docstring_options:
              warnings: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: false
nav:
  - Home: index.md
  - Getting started:
      - Installation and first run: getting-started.md
      - Your own demonstrations, task and robot: walkthrough.md
      - Learning through controllers: learning-through-controllers.md
      - Security: security.md
  - Thesis chapters:
      - Thesis → module → experiment: thesis-map.md
      - "Chapter 3: ALSPG": chapter-3-alspg.md
      - "Chapters 4–5: SLS and nullspace": chapter-4-5-sls-nullspace.md
      - "Chapter 6: pushing and impedance": chapter-6-pushing-impedance.md
      - "Chapter 7: active learning": chapter-7-active-learning.md
      - "Chapter 8: learning through controllers": chapter-8-outlook.md
      - Optimal-control speed: optimal-control-speed.md
  - API reference:
      - anticipatory.lfd: api/lfd.md
      - anticipatory.control: api/control.md
      - anticipatory.experiments: api/experiments.md
  - Reference:
      - Data formats: data.md
      - Differentiability of the controllers: differentiability.md
      - Experiments: experiments.md
