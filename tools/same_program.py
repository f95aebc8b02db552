"""Whether a renaming changed a program: each module as revision BASE holds it, its names mapped OLD=NEW, against
the work tree's, compared as syntax trees (docstrings and comments aside) and the differences printed as code.
No output beside "same program" means nothing but the names changed; imports written another way show up as
the lines they are. Seconds.

    python tools/same_program.py BASE madri_core/sim/plan.py madri_core/sim/episode.py --rename hp=take_point hp2=give_point
"""
from __future__ import annotations

import argparse
import ast
import difflib
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _strip_docstrings(tree: ast.AST) -> None:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]


def normalised(source: str, rename: dict[str, str]) -> list[str]:
    """The module's code without docstrings, every identifier in `rename` replaced, one line per statement."""
    tree = ast.parse(source)
    _strip_docstrings(tree)
    for node in ast.walk(tree):
        for field in ("id", "arg", "attr", "name", "asname"):
            value = getattr(node, field, None)
            if isinstance(value, str) and value in rename:
                setattr(node, field, rename[value])
        if isinstance(node, ast.alias) and node.asname == node.name.rsplit(".", 1)[-1]:
            node.asname = None  # `import x as x` is `import x`
    return ast.unparse(tree).splitlines()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", help="the revision before the renaming")
    ap.add_argument("files", nargs="+", help="modules, relative to the repository")
    ap.add_argument("--rename", nargs="*", default=[], metavar="OLD=NEW", help="the names the renaming changed")
    args = ap.parse_args()
    rename = dict(pair.split("=", 1) for pair in args.rename)
    same = True
    for path in args.files:
        old = subprocess.run(["git", "show", f"{args.base}:{path}"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout
        diff = list(difflib.unified_diff(normalised(old, rename), normalised((ROOT / path).read_text(), {}),
                                         f"{args.base}:{path}", path, lineterm="", n=0))
        print(f"{path}: " + ("same program" if not diff else "differs:"))
        print("\n".join(diff[2:]), end="\n" if diff else "")
        same &= not diff
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
