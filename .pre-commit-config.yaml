# pre-commit install: ruff's linter and formatter (the version pinned in requirements.txt) before each commit.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
