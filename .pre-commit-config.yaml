# What .ci/run checks before the tests, run on commit from the active virtual environment
# (`pip install -e ".[lint]" pre-commit`, then `pre-commit install`). Every hook is local and runs
# the installed tool, so no hook repository is fetched. `pre-commit run --all-files` checks the tree.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types_or: [python, pyi]
      # mypy and lint-imports read their targets from pyproject.toml: the whole package, once.
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        pass_filenames: false
        types_or: [python, pyi, toml]
      - id: lint-imports
        name: lint-imports (the layers contract)
        entry: lint-imports
        language: system
        pass_filenames: false
        types_or: [python, toml]
