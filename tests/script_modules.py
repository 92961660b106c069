"""Load a script of the tree (a recipe, a benchmark: neither is a package) as a module, for tests to call its
functions.  `from script_modules import load_script` (tests/ is on sys.path: pytest prepends it)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_script(path: str, name: str) -> ModuleType:
    """The file `path` (relative to the repository root) executed as module `name`, registered in `sys.modules`
    (a dataclass defined there looks its module up by name)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
