"""MkDocs hook: serve the figures of ``benchmarks/results/`` to the pages that show them.

The pages link results files by their place in the repository (``../benchmarks/results/x.png``
from ``docs/``), so the same Markdown shows them on the repository's web view; mkdocs only knows
files under ``docs/``.  This hook adds each results file a page links to, under ``results/`` in
the site, and rewrites nothing: the link resolves to the added file, and a link to a results
file that does not exist is reported as broken, as any other link.
"""
from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File, InclusionLevel

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
SUFFIXES = {".png", ".svg", ".gif", ".json", ".csv"}     # not .md: those would become pages


def on_files(files, config):
    docs = Path(config["docs_dir"]).resolve()
    for path in sorted(RESULTS.rglob("*")):
        if path.is_file() and path.suffix in SUFFIXES:
            rel = path.relative_to(RESULTS).as_posix()
            f = File.generated(config, f"results/{rel}", abs_src_path=str(path), inclusion=InclusionLevel.INCLUDED)
            # The pages write ../benchmarks/results/<rel> (from docs/) or ../../... (from docs/x/):
            # both resolve, relative to docs/, to this src_uri.
            f.src_uri = Path("..", *path.relative_to(docs.parent).parts).as_posix()
            f.dest_uri = f"results/{rel}"
            files.append(f)
    return files
