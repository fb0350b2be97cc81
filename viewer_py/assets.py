"""Where the non-Python assets live: web/ (the browser viewer) and shaders/ (WGSL, GLSL).

In a checkout (and an editable install) they are the repository's own folders; a regular
``pip install .`` carries them as package data of ``tele360_assets`` (see pyproject.toml).
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def _find(name: str) -> Path:
    local = REPO_ROOT / name
    if local.is_dir():
        return local
    spec = importlib.util.find_spec(f"tele360_assets.{name}")
    if spec and spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0])
    raise FileNotFoundError(f"tele360's {name}/ folder is missing: reinstall the package (pip install .)")


def web_dir() -> Path:
    return _find("web")


def shaders_dir() -> Path:
    return _find("shaders")
