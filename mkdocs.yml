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
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
nav:
  - Home: index.md
  - Guide:
      - Loading datasets: loading-datasets.md
      - Environment transforms: transforms.md
  - API reference:
      - manipagents.data: api/data.md
      - manipagents.envs: api/envs.md
      - manipagents.modules: api/modules.md
      - manipagents.losses: api/losses.md
      - manipagents.trainers: api/trainers.md
