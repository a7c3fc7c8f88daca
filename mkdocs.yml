site_name: manipagents
site_description: Composable TorchRL agents for robot manipulation learned from demonstrations
repo_name: manipagents
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              # the docstrings document related arguments together ("seq_len / n_step: ...")
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
nav:
  - Home: index.md
  - Installation and quickstart: installation.md
  - Concepts: concepts.md
  - Tutorials:
      - Load a LeRobot dataset: loading-datasets.md
      - Train IRIS: train-iris.md
      - Compose losses: compose-losses.md
      - Write your own transform: write-transform.md
      - Environment transforms: transforms.md
      - Reproduce the robomimic study: robomimic-study.md
      - Scaling out: scaling-out.md
      - Add your own task: add-task.md
      - Add an algorithm: add-algorithm.md
  - Algorithms:
      - BC: algorithms/bc.md
      - BC-RNN: algorithms/bc-rnn.md
      - HBC: algorithms/hbc.md
      - BCQ: algorithms/bcq.md
      - CQL: algorithms/cql.md
      - IRIS: algorithms/iris.md
      - GAIL + PPO: algorithms/gail-ppo.md
  - API reference:
      - manipagents.data: api/data.md
      - manipagents.envs: api/envs.md
      - manipagents.modules: api/modules.md
      - manipagents.losses: api/losses.md
      - manipagents.trainers: api/trainers.md
