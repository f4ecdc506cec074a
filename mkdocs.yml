site_name: asmc-jax
site_description: A differentiable, batched JAX simulator of sliding mode control of serial robots under actuator faults.
repo_name: asmc-jax
docs_dir: docs
strict: true
validation:
  omitted_files: warn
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

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_if_no_docstring: false
            merge_init_into_class: true
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - The paper's case study: guide/case-study.md
      - Using the library: guide/library.md
      - Robustness sweeps: guide/sweeps.md
      - Gain autotuning: guide/tuning.md
      - The real loop: guide/real-loop.md
      - Bring your own robot: guide/robots.md
      - The MJX plant: guide/mjx.md
      - The command line: guide/cli.md
      - Examples: guide/examples.md
      - Notebooks: guide/notebooks.md
  - Notebooks:
      - The case study: notebooks/paper_case_study.ipynb
      - Degradation heatmaps: notebooks/degradation_heatmaps.ipynb
      - Monte-Carlo robustness: notebooks/monte_carlo.ipynb
      - Autotuning: notebooks/autotune.ipynb
  - Design:
      - Architecture: design/architecture.md
      - Where the paper is silent: design/paper-choices.md
      - The fused engine and its adjoint: design/fused-engine.md
      - Validation and store integrity: design/validation.md
      - Tests and CI: design/tests.md
  - Results:
      - Headline numbers: results/index.md
      - Benchmarks: results/benchmarks.md
      - Tuning experiments: results/tuning.md
      - The real loop: results/real-loop.md
      - A sweep of 10^7 rollouts: results/sweep-scale.md
      - Optimisation log: results/optimisation-log.md
  - API reference:
      - asmc_jax: api/index.md
      - model: api/model.md
      - dynamics: api/dynamics.md
      - control: api/control.md
      - plants: api/plants.md
      - engines: api/engines.md
      - io: api/io.md
      - spec: api/spec.md
      - sweep: api/sweep.md
      - tuning: api/tuning.md
      - studies and viz: api/studies.md
