site_name: ctrnn-torchrl
site_description: TorchRL components reproducing Arie et al. (2007), a CTRNN actor-critic that learns a pendulum swing-up from the angle alone
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - Results:
      - What the runs show: findings.md
      - The paper's learner, the search: results.md
      - PPO with each core: ppo_pomdp.md
      - Recurrent SAC: sac_pomdp.md
      - The POMDP suite: suite.md
  - Readings of the paper: readings.md
  - The agents' harness: agents.md
  - Sweeps on Ray Tune: sweeps.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # the docstrings name grouped keywords ("low, high") and leave the types to the signatures
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
