# The docs site: `make docs` builds it into site/ (served by `dexstudio serve` at /guide);
# `make test` builds it with --strict, so a broken link or anchor fails the suite. The CLI and
# REST references are generated from the parsers and the OpenAPI schema (docs/hooks.py).
site_name: DexStudio
site_description: Demonstrations and learning for the Adroit hand
docs_dir: docs
site_dir: site
use_directory_urls: false  # plain .html files: served under /guide and readable from disk
exclude_docs: |
  hooks.py
theme:
  name: material
  font: false  # no Google Fonts: the site works offline
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
plugins:
  - search
hooks:
  - docs/hooks.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
nav:
  - Home: index.md
  - Guides:
      - Demonstrators: guide/demonstrators.md
      - What makes a recording train: demonstrating.md
      - Researchers: guide/researchers.md
      - Tasks and data: guide/data.md
      - Operators: guide/operators.md
  - Reference:
      - Command line: reference/cli.md
      - REST API: reference/rest.md
  - Results:
      - Measured results: results.md
      - Thesis scorecard: scorecard.md
      - Benchmarks: benchmarks.md
      - Lab notebook: notebook/benchmarks.md
extra:
  generator: false  # no "made with" footer link to the theme's site
