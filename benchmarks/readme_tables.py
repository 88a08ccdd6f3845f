#!/usr/bin/env python
"""Copy the saved benchmark tables into README.md between their marker comments.

    .venv/bin/python benchmarks/readme_tables.py

Each table lives in ``benchmarks/results/<name>.md``; the README holds it between
``<!-- <name>:begin -->`` and ``<!-- <name>:end -->``. Tables are written by the benchmarks themselves;
this only copies them, so the README never holds a figure that no script produced.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TABLES = ("neighbours", "neighbours_default_allocator", "validation", "gradients", "batching", "datasets", "runtime_vs_error", "stress", "peers",
          "compile", "boundaries", "stages", "scaling",
          "scaling_default_allocator")


def main() -> int:
    readme = ROOT / "README.md"
    text = readme.read_text()
    for name in TABLES:
        source = ROOT / "benchmarks" / "results" / f"{name}.md"
        if not source.exists():  # only a --quick run so far
            source = source.with_name(f"{name}_quick.md")
        pattern = re.compile(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)", re.S)
        if not source.exists() or not pattern.search(text):
            continue
        lines = source.read_text().strip().splitlines()
        if lines and lines[0].startswith("# "):  # the file's own title; the README has its heading
            lines = lines[1:]
        body = "\n".join(lines).strip() + "\n"
        text = pattern.sub(lambda m: m.group(1) + body + m.group(2), text)
    tmp = readme.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
