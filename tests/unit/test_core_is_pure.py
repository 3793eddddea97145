"""The core library imports no I/O framework: checked on the source and on a live import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import orthosis

# matplotlib too: drawing a figure belongs to the command that writes it, not to the core.
FORBIDDEN = ("zenoh", "fastapi", "uvicorn", "mcap", "starlette", "matplotlib")
CORE = Path(__file__).resolve().parents[2] / "shared" / "orthosis"


def imported_roots(path: Path) -> set[str]:
    roots: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def test_no_core_module_imports_an_io_framework() -> None:
    sources = sorted(CORE.rglob("*.py"))
    assert len(sources) > 10  # the walk really found the library
    offenders = {
        str(path.relative_to(CORE)): sorted(imported_roots(path) & set(FORBIDDEN))
        for path in sources
        if imported_roots(path) & set(FORBIDDEN)
    }
    assert offenders == {}


def test_importing_every_core_module_loads_no_io_framework() -> None:
    modules = sorted(
        "orthosis." + ".".join(path.relative_to(CORE).with_suffix("").parts)
        for path in CORE.rglob("*.py")
        if path.name != "__init__.py"
    )
    program = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r}))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", program], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "[]"
    assert Path(orthosis.__file__).parent.name == "orthosis"


def imported_modules(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_the_engines_do_not_import_the_model_file_format() -> None:
    engines = [CORE / "algorithm" / "streaming.py", CORE / "algorithm" / "batch.py"]
    imports = {path.name: sorted(imported_modules(path)) for path in engines}
    assert all(imports.values())  # the files were found and parsed
    offenders = {
        name: [module for module in modules if module.startswith("orthosis.model")]
        for name, modules in imports.items()
    }
    assert offenders == {"streaming.py": [], "batch.py": []}


def test_no_folder_of_the_core_holds_more_than_twelve_modules() -> None:
    folders = [
        CORE,
        *(path for path in CORE.iterdir() if path.is_dir() and path.name != "__pycache__"),
    ]
    sizes = {
        str(folder.relative_to(CORE.parent)): len(
            [path for path in folder.glob("*.py") if path.name != "__init__.py"]
        )
        for folder in folders
    }
    assert len(sizes) > 5
    assert {folder: size for folder, size in sizes.items() if size > 12} == {}
