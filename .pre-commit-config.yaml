# Hygiene checks, configured in pyproject.toml ([tool.ruff], [tool.importlinter], [tool.mypy]).
# Local hooks: they run the tools of the environment (pip install -e '.[dev]'), so the versions
# are the ones the project pins; .ci/run runs the same four.
#   pre-commit install          # once per clone
#   pre-commit run --all-files
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format (check only)
        entry: ruff format --check --diff
        language: system
        types: [python]
      - id: lint-imports
        name: import-linter contracts (layers)
        entry: lint-imports
        language: system
        pass_filenames: false
        types: [python]
      - id: mypy
        name: mypy (runtime, control, drivers/interface.py)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
