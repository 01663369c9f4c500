# pre-commit install   (once per clone; the tools come from pip install -e ".[lint,docs]" -c .ci/constraints.txt)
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
      - id: readme-blocks
        name: generated README and docs blocks are current
        entry: python -m benchmarks.readme_table --check
        language: system
        pass_filenames: false
        files: ^(README\.md|docs/.*\.md|benchmarks/results/|benchmarks/readme_table\.py|jaxfrenet/)
      - id: mkdocs
        name: mkdocs build --strict
        entry: mkdocs build --strict -q -f docs/mkdocs.yml
        language: system
        pass_filenames: false
        files: ^(docs/|jaxfrenet/|benchmarks/results/)
