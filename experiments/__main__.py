"""``make experiments`` / ``python -m experiments [SCRIPT [ARGS...]]``.

Without arguments it lists the scripts (every ``experiments/<name>.py`` with a ``main``);
``python -m experiments compare --tiny`` runs ``experiments/compare.py``'s ``main`` with the
remaining arguments; ``python -m experiments all --tiny`` runs compare, fig14_pointer and
report in that order (the GPU study runs them piece by piece instead: see compare.py).
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
NOT_SCRIPTS = {"__main__", "__init__", "stats"}
ALL = ("compare", "fig14_pointer", "report")


def scripts() -> dict[str, str]:
    """``{name: first docstring line}`` of the runnable scripts."""
    out = {}
    for p in sorted(HERE.glob("*.py")):
        if p.stem in NOT_SCRIPTS:
            continue
        text = p.read_text()
        if "def main(" not in text:
            continue
        doc = text.split('"""')[1].strip().splitlines()[0] if text.startswith('"""') else ""
        out[p.stem] = doc
    return out


def run(name: str, argv: list[str]):
    mod = importlib.import_module(f"experiments.{name}")
    return mod.main(argv)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    found = scripts()
    if not argv or argv[0] in ("-h", "--help", "list"):
        print("usage: python -m experiments SCRIPT [ARGS...]   (make experiments ARGS='...')\n")
        for name, doc in found.items():
            print(f"  {name:16s} {doc}")
        print(f"  {'all':16s} {' -> '.join(ALL)} with the same ARGS (--tiny is passed on)")
        return
    name, rest = argv[0], argv[1:]
    if name == "all":
        tiny = ["--tiny"] if "--tiny" in rest else []
        run("compare", rest)
        run("fig14_pointer", tiny)
        run("report", [])
        return
    if name not in found:
        raise SystemExit(f"unknown experiment {name!r}; choose from {sorted(found)} or 'all'")
    run(name, rest)


if __name__ == "__main__":
    main()
