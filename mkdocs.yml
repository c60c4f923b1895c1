site_name: netalt
site_description: "Hamilton's rule for enabling altruism in multi-agent systems: collaborative CLFs, batched QP filters, differentiable runs"
docs_dir: docs
site_dir: site
use_directory_urls: false
theme:
  name: mkdocs
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting_started.md
  - User guide:
      - Your own dynamics: custom_dynamics.md
      - The rule and the trajectory file: rule.md
      - Recorders: recorders.md
      - QP solvers: solvers.md
      - Scenarios and the CLI: scenarios.md
      - Figures and animations: figures.md
      - Watching a run in Rerun: rerun.md
      - Sweeps: sweeps.md
      - Safety barriers: barriers.md
      - Bicycle platoons: platoon.md
      - Differentiable runs: differentiable.md
  - Theory: theory.md
  - Experiments: experiments.md
  - Reliability: reliability.md
  - Performance:
      - Performance: performance.md
      - Pipeline benchmarks: benchmarks_pipeline.md
  - API reference: api.md
