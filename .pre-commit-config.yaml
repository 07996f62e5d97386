# pre-commit install   (then ruff checks and formats what each commit changes; `make lint` runs
# the same over the whole tree, as CI does)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
