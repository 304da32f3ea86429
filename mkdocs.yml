site_name: fwm-gym
site_description: Pixel Gymnasium environments turned into imagined worlds by foundation models.
strict: true
docs_dir: docs
exclude_docs: |
  hooks/
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
            extensions:
              - docs/hooks/griffe_doctest.py:DoctestFences
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false

validation:
  # Pages outside the nav are built all the same: a benchmark's output tables under docs/lab/<run>/
  # are reached from their diary page's links (tests/test_docs.py checks that the nav's pages exist).
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts:
      - The world spec: concepts/spec.md
      - Perception: concepts/perception.md
      - Imagination: concepts/imagination.md
      - Predictors: concepts/predictors.md
      - Safety: concepts/safety.md
  - How-tos:
      - Wrap your env: how-to/wrap-your-env.md
      - Train in imagination: how-to/train-in-imagination.md
      - Shield a controller: how-to/shield-a-controller.md
      - Evaluate like the paper: how-to/evaluate-like-the-paper.md
      - Bring a model or a server: how-to/bring-a-model.md
      - Run on a cluster: how-to/cluster.md
      - Train for the real task (fwm-gym dream): how-to/dream.md
  - Guide:
      - Worlds and ids: guide/worlds.md
      - The LLM world model: guide/llm.md
      - Many envs, one pass: guide/vector-envs.md
      - The command line: guide/cli.md
      - Bad input: guide/bad-input.md
      - Architecture: guide/architecture.md
  - API reference:
      - Envs: reference/envs.md
      - World spec: reference/spec.md
      - Pipeline: reference/pipeline.md
      - Predictors: reference/predictors.md
      - LLM world model: reference/llm.md
      - Safety shield: reference/shield.md
      - Experiments: reference/experiments.md
      - Testing helpers: reference/testing.md
  - Lab:
      - Overview: lab/index.md
      - The paper's experiments: lab/results.md
      - Fidelity: lab/fidelity.md
      - The pretrained model: lab/pretrained.md
      - Speed of the LLM step: lab/speed.md
      - Speed on an AVX2-only CPU: lab/speed-avx2.md
      - The safety shield: lab/shield.md
      - Training in imagination: lab/training-in-imagination.md
      - Agents for the real task (fwm-gym dream): lab/dream.md
      - The rotation-aware rebuild: lab/rotation.md
      - Autospec (world specs from a rollout): lab/autospec.md
      - Smaller measurements: lab/notes.md
      - "eval tables: cart pole": lab/results/cartpole.md
      - "eval tables: lunar lander": lab/results/lunar_lander.md
      - "eval tables: Gymnasium's cart pole": lab/results/gym_cartpole.md
      - "eval tables: Gymnasium's lander": lab/results/gym_lunar_lander.md
      - "Pretrained model: shield rows": lab/pretrained/shield_cartpole.md
