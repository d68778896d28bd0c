# The docs site: `.venv/bin/mkdocs build` writes ./site (the `docs` extra pins MkDocs).
# tests/test_docs.py builds it strictly (part of `make test`) and checks the links MkDocs
# cannot: those from README.md and docs/ to repository files outside docs/ (written from
# the repository root, `/results/...`, which MkDocs leaves as they are).
site_name: g1reach
site_description: Energy-aware learned reaching for the Unitree G1 left arm
docs_dir: docs
site_dir: site
# pages as site/<page>.html: the site opens from disk, without a server
use_directory_urls: false
# every warning fails the build (a broken link, anchor or page)
strict: true
validation:
  omitted_files: warn       # a page under docs/ that the nav leaves out
  not_found: warn           # a link to a page or file that docs/ does not have
  anchors: warn             # a link to an anchor the target page does not have
  unrecognized_links: warn  # a relative link that names no file (e.g. a folder)
  absolute_links: ignore    # /path: a repository file, checked by tests/test_docs.py
theme:
  name: mkdocs
  highlightjs: false        # it loads from a CDN; the robot PC is offline
  navigation_depth: 3
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
nav:
  - Home: index.md
  - Architecture: architecture.md
  - Service API: service.md
  - Settings: settings.md
  - Safety: safety.md
  - Robot link and health: robot.md
  - Energy and the oracle: energy.md
  - Reproduction: reproduction.md
  - Training: training.md
  - Machines and install: machines.md
  - Fleet archive: fleet.md
  - Benchmarks: benchmarks.md
  - Known limitations: limitations.md
