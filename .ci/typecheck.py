"""mypy on the package as it is installed: ``python .ci/typecheck.py [mypy args]``.

pyproject's ``package-dir`` installs ``runtime/`` as ``a4d_edge.runtime`` and ``export/``
as ``a4d_edge.export``. mypy cannot follow setuptools' editable-install finder, so this
builds that layout from symlinks under ``build/typecheck`` (from ``package-dir``, nothing
spelled twice), runs ``mypy -p a4d_edge`` on it with the ``[tool.mypy]`` config, and
prints findings with the source paths (``runtime/swap.py``, not the symlinked one).
Exit status is mypy's.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
TREE = ROOT / "build" / "typecheck"
SKIP = {"__pycache__"}


def package_dirs() -> dict[str, Path]:
    """``{"a4d_edge": .../a4d_edge, "a4d_edge.runtime": .../runtime, ...}`` from pyproject."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        mapping = tomllib.load(f)["tool"]["setuptools"]["package-dir"]
    return {pkg: ROOT / src for pkg, src in mapping.items()}


def build_tree(dirs: dict[str, Path]) -> dict[Path, Path]:
    """Symlink every mapped package into its installed place; returns {link dir: source dir}."""
    shutil.rmtree(TREE, ignore_errors=True)
    links: dict[Path, Path] = {}
    for pkg in sorted(dirs, key=lambda p: p.count(".")):
        target = TREE.joinpath(*pkg.split("."))
        target.mkdir(parents=True, exist_ok=True)
        links[target] = dirs[pkg]
        mapped_children = {p.rsplit(".", 1)[1] for p in dirs if p.rsplit(".", 1)[0] == pkg and "." in p}
        for entry in sorted(dirs[pkg].iterdir()):
            if entry.name in SKIP or entry.name in mapped_children:
                continue
            (target / entry.name).symlink_to(entry)
    return links


def main(argv: list[str]) -> int:
    from mypy import api

    links = build_tree(package_dirs())
    os.environ["MYPYPATH"] = str(TREE)
    out, err, status = api.run(["--config-file", str(ROOT / "pyproject.toml"), "-p", "a4d_edge", *argv])
    # longest link first: a4d_edge/runtime/ before a4d_edge/
    prefixes = sorted(((str(link.relative_to(ROOT)) + os.sep, str(src.relative_to(ROOT)) + os.sep)
                       for link, src in links.items()), key=lambda p: -len(p[0]))
    for line in out.splitlines():
        for link, src in prefixes:
            if line.startswith(link):
                line = src + line[len(link):]
                break
        print(line)
    sys.stderr.write(err)
    return status


if __name__ == "__main__":
    os.chdir(ROOT)
    sys.exit(main(sys.argv[1:]))
