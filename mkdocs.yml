# The documentation site: `mkdocs build --strict` (run by `make test`) fails on dead links and pages left out of
# the nav. The reference pages' tables are generated from the code by docs/hooks/reference.py at build time.
site_name: caesar-labels
site_description: A pseudo-label service for unsupervised LiDAR registration (CAESAR)
repo_name: caesar-labels
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/reference.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
    anchors: warn
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    primary: indigo
markdown_extensions:
  - admonition
  - tables
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Install, the wheel and the image: guides/install.md
      - Label an archive: guides/labeling.md
      - Your own archive (folders): guides/own-archive.md
      - The service: guides/service.md
      - Cluster and buckets: guides/cluster-and-buckets.md
      - Query a store: guides/querying-stores.md
      - Label confidence: guides/confidence.md
      - The scan cache: guides/scan-cache.md
      - Train a student: guides/training.md
      - At archive scale: guides/scale.md
      - Faults it survives: guides/faults.md
  - Concepts:
      - The method as implemented: concepts/method.md
      - Architecture and data flow: concepts/architecture.md
      - The label store: concepts/label-store.md
      - The evaluation protocol: concepts/evaluation-protocol.md
  - Reference:
      - Command line: reference/cli.md
      - REST API: reference/rest-api.md
      - Service settings: reference/settings.md
      - Labeler and trainer configs: reference/configs.md
      - Exit codes: reference/exit-codes.md
  - Benchmarks:
      - Overview: benchmarks/index.md
      - Labelers and the loop: benchmarks/labelers.md
      - Kernels and the scan cache: benchmarks/kernels.md
      - Storage and the synthetic world: benchmarks/storage.md
      - Cost at scale: benchmarks/scale.md
  - Development:
      - Testing: development/testing.md
      - Plugins: development/plugins.md
      - Decisions not kept: development/decisions.md
