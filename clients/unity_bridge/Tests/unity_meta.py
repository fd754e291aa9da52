"""Writes (or, with --check, verifies) the package's Unity `.meta` files.

Unity ignores an asset without a `.meta` file in a read-only package (one installed from a git
URL), so every file and folder of the package has one, with a GUID derived from its path: the
same file keeps its GUID across runs and machines, and two files never share one. Folders whose
name ends in `~` (Samples~) and dot files are invisible to Unity and get none.

    python clients/unity_bridge/Tests/unity_meta.py          # write missing or stale ones
    python clients/unity_bridge/Tests/unity_meta.py --check  # exit 1 if any is missing or stale
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent
NAME = "org.seantogether.unity-bridge"

_TAIL = "  externalObjects: {}\n  userData:\n  assetBundleName:\n  assetBundleVariant:\n"
IMPORTERS = {
    ".cs": "MonoImporter:\n  externalObjects: {}\n  serializedVersion: 2\n  defaultReferences: []\n"
           "  executionOrder: 0\n  icon: {instanceID: 0}\n  userData:\n  assetBundleName:\n"
           "  assetBundleVariant:\n",
    ".asmdef": "AssemblyDefinitionImporter:\n" + _TAIL,
    ".md": "TextScriptImporter:\n" + _TAIL,
}


def guid(relative: str) -> str:
    return hashlib.md5(f"{NAME}:{relative}".encode()).hexdigest()


def assets(root: Path = PACKAGE) -> list[Path]:
    """Every file and folder Unity imports from the package, the root excluded."""
    out = []
    for path in sorted(root.rglob("*")):
        parts = path.relative_to(root).parts
        if any(p.startswith(".") or p.endswith("~") or p == "__pycache__" for p in parts):
            continue
        if path.suffix == ".meta":
            continue
        out.append(path)
    return out


def meta_text(path: Path, root: Path = PACKAGE) -> str:
    relative = path.relative_to(root).as_posix()
    head = f"fileFormatVersion: 2\nguid: {guid(relative)}\n"
    if path.is_dir():
        return head + "folderAsset: yes\nDefaultImporter:\n" + _TAIL
    if path.name == "package.json":
        return head + "PackageManifestImporter:\n" + _TAIL
    return head + IMPORTERS.get(path.suffix, "DefaultImporter:\n" + _TAIL)


def problems(root: Path = PACKAGE) -> list[str]:
    found = []
    wanted = {Path(str(p) + ".meta"): p for p in assets(root)}
    for meta, asset in wanted.items():
        if not meta.exists():
            found.append(f"missing {meta.relative_to(root)}")
        elif meta.read_text(encoding="utf-8") != meta_text(asset, root):
            found.append(f"stale {meta.relative_to(root)}")
    for meta in root.rglob("*.meta"):
        if meta not in wanted:
            found.append(f"orphan {meta.relative_to(root)}")
    return found


def main(argv: list[str]) -> int:
    if "--check" in argv:
        found = problems()
        for problem in found:
            print(problem)
        return 1 if found else 0
    for asset in assets():
        meta = Path(str(asset) + ".meta")
        text = meta_text(asset)
        if not meta.exists() or meta.read_text(encoding="utf-8") != text:
            meta.write_text(text, encoding="utf-8")
    for meta in PACKAGE.rglob("*.meta"):
        if not Path(str(meta)[:-5]).exists():
            meta.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
