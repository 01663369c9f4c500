# pre-commit install   (once per clone; the tools come from pip install -e ".[lint,docs]")
# The hooks run the tools installed in the active environment (language: system), so they need
# no download of their own and use the versions pinned in .ci/constraints.txt.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi, jupyter]
        require_serial: true
