"""The package's shape, as docs/architecture.md states it: imports only go up the layers, no
underscored name crosses a file, tests/benchmarks/notebooks use public API, no module is
over 700 lines, and the README's tour works with `import jaxik` alone."""

from __future__ import annotations

import ast
import json
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SRC = REPO / "src"

# The layers, bottom first (docs/architecture.md). A module may import its own layer and the
# ones below, never one above; the longest matching prefix decides a module's layer.
LAYERS = [
    (
        "base",
        [
            "jaxik._atomic",
            "jaxik._cache",
            "jaxik._xla",
            "jaxik._version",
            "jaxik._moved",
            "jaxik._concrete",
            "jaxik._npquat",
            "jaxik.quat",
            "jaxik.skeleton",
            "jaxik._bspline_basis",
            "jaxik._bspline_qi",
            "jaxik._bspline_fits",
            "jaxik.bspline",
        ],
    ),
    ("kinematics", ["jaxik.pose", "jaxik.fk", "jaxik.rootframe"]),
    ("bodies", ["jaxik._skin_blocks", "jaxik.mesh", "jaxik.skinning"]),
    ("ik", ["jaxik.solvers"]),
    ("ground", ["jaxik.ground"]),
    ("editing", ["jaxik.editing"]),
    ("files", ["jaxik.io"]),
    ("pictures", ["jaxik.examples", "jaxik._editplot", "jaxik.viz"]),
    ("batch", ["jaxik.batch"]),
    ("apps", ["jaxik.demo", "jaxik.cli", "jaxik.studio"]),
    ("face", ["jaxik"]),
]
MAX_LINES = 700
# A test may import an internal only to check it against its public twin, and says so with
# a comment starting "# internal:" on the line above the import.
MARKER = "# internal:"


def _layer(module: str) -> int | None:
    """The layer of a module: the longest prefix in LAYERS naming it or a package above it
    (`jaxik` itself matches only the package's `__init__`)."""
    best = None
    for k, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            inside = module == p or (p != "jaxik" and module.startswith(p + "."))
            if inside and (best is None or len(p) > best[1]):
                best = (k, len(p))
    return None if best is None else best[0]


def _module_name(path: pathlib.Path) -> tuple[str, str]:
    parts = path.relative_to(SRC).with_suffix("").parts
    module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    package = module if parts[-1] == "__init__" else module.rsplit(".", 1)[0]
    return module, package


def _imports(tree: ast.AST, package: str):
    """(line, imported module, imported names) for every import, at any depth."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [a.name for a in node.names]
            if node.module is None:  # from . import x: x is a module, or a name of the package
                for name in names:
                    if _is_module(f"{target}.{name}"):
                        yield node.lineno, f"{target}.{name}", []
                    else:
                        yield node.lineno, target, [name]
            else:
                yield node.lineno, target, names
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, []


def _is_module(dotted: str) -> bool:
    path = SRC.joinpath(*dotted.split("."))
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


def _private(dotted: str) -> bool:
    return any(p.startswith("_") and not p.startswith("__") for p in dotted.split("."))


SOURCES = sorted(SRC.rglob("*.py"))


def test_imports_go_only_up_the_layers():
    bad = []
    for path in SOURCES:
        module, package = _module_name(path)
        mine = _layer(module)
        assert mine is not None, f"{module} has no layer in LAYERS (and docs/architecture.md)"
        for line, target, _ in _imports(ast.parse(path.read_text()), package):
            if not target.startswith("jaxik"):
                continue
            theirs = _layer(target)
            assert theirs is not None, f"{path}:{line}: {target} has no layer"
            if theirs > mine:
                bad.append(
                    f"{path.relative_to(REPO)}:{line}: {module} ({LAYERS[mine][0]}) "
                    f"imports {target} ({LAYERS[theirs][0]})"
                )
    assert not bad, "imports going down the layers:\n" + "\n".join(bad)


def test_no_underscored_name_crosses_a_file():
    bad = []
    for path in SOURCES:
        module, package = _module_name(path)
        tree = ast.parse(path.read_text())
        for line, target, names in _imports(tree, package):
            for name in names:
                if name.startswith("_") and not name.startswith("__"):
                    bad.append(f"{path.relative_to(REPO)}:{line}: imports {name} from {target}")
        # `module._name` on an imported jaxik module
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module is None:
                for a in node.names:
                    aliases[a.asname or a.name] = a.name
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("jaxik"):
                        aliases[a.asname or a.name.split(".")[0]] = a.name
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                bad.append(
                    f"{path.relative_to(REPO)}:{node.lineno}: uses {node.value.id}.{node.attr}"
                )
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("getattr", "setattr", "hasattr")
                and len(node.args) > 1
                and isinstance(node.args[1], ast.Constant)
                and isinstance(node.args[1].value, str)
                and node.args[1].value.startswith("_")
                and not node.args[1].value.startswith("__")
                and isinstance(node.args[0], ast.Name)
                and node.args[0].id in aliases
            ):
                bad.append(
                    f"{path.relative_to(REPO)}:{node.lineno}: {node.func.id} of a private name"
                )
    assert not bad, "underscored names used across files:\n" + "\n".join(bad)


def _client_code():
    """(where, source) of tests, benchmarks, tools and notebook code cells."""
    for folder in ("tests", "benchmarks", "tools"):
        for path in sorted((REPO / folder).rglob("*.py")):
            yield str(path.relative_to(REPO)), path.read_text()
    for path in sorted((REPO / "notebooks").glob("*.ipynb")):
        cells = json.loads(path.read_text())["cells"]
        code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
        yield (
            str(path.relative_to(REPO)),
            "\n".join(
                line for line in code.splitlines() if not line.lstrip().startswith(("%", "!"))
            ),
        )


def test_tests_benchmarks_and_notebooks_use_public_api():
    bad = []
    for where, text in _client_code():
        lines = text.splitlines()
        for line, target, names in _imports(ast.parse(text), ""):
            if not target.startswith("jaxik"):
                continue
            private = _private(target) or any(_private(n) for n in names)
            marked = line > 1 and lines[line - 2].strip().startswith(MARKER)
            if private and not marked:
                bad.append(f"{where}:{line}: {lines[line - 1].strip()}")
        for node in ast.walk(ast.parse(text)):  # jaxik.demo._foot_bones and the like
            if isinstance(node, ast.Attribute) and node.attr.startswith("_"):
                chain, value = [node.attr], node.value
                while isinstance(value, ast.Attribute):
                    chain.append(value.attr)
                    value = value.value
                if (
                    isinstance(value, ast.Name)
                    and value.id == "jaxik"
                    and not node.attr.startswith("__")
                ):
                    bad.append(f"{where}:{node.lineno}: jaxik.{'.'.join(reversed(chain))}")
    assert not bad, "private imports (mark a twin check with '# internal: why'):\n" + "\n".join(bad)


def test_no_module_is_over_700_lines():
    long = {
        str(p.relative_to(REPO)): n
        for p in SOURCES
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_architecture_doc_names_every_module():
    doc = (REPO / "docs" / "architecture.md").read_text()
    missing = []
    for path in SOURCES:
        rel = path.relative_to(SRC / "jaxik").as_posix()
        if path.name == "__init__.py" and path.parent != SRC / "jaxik":
            rel = path.parent.relative_to(SRC / "jaxik").as_posix() + "/"
        if f"`{rel}`" not in doc:
            missing.append(rel)
    assert not missing, f"docs/architecture.md does not describe: {missing}"


def test_the_tour_works_with_import_jaxik_alone():
    """Every `jaxik.X` the README names exists after `import jaxik` (in a fresh process, so
    nothing imported by other tests helps)."""
    import re

    readme = (REPO / "README.md").read_text()
    names = sorted(set(re.findall(r"\bjaxik\.([A-Za-z_][\w.]*)", readme)))
    names = [n.rstrip(".") for n in names if not n.startswith(("md", "py"))]
    code = (
        "import jaxik, sys\n"
        f"names = {names!r}\n"
        "missing = []\n"
        "for n in names:\n"
        "    obj = jaxik\n"
        "    try:\n"
        "        for part in n.split('.'):\n"
        "            obj = getattr(obj, part)\n"
        "    except AttributeError:\n"
        "        missing.append(n)\n"
        "print(missing)\n"
        "sys.exit(1 if missing else 0)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, (
        f"README names missing after import jaxik: {done.stdout}{done.stderr}"
    )
    assert len(names) > 10  # the tour does name things


@pytest.mark.parametrize("name", ["fk", "solve", "edit", "skin"])
def test_top_level_verbs_are_functions_and_their_namespaces_are_modules(name):
    import types

    import jaxik

    assert callable(getattr(jaxik, name))
    namespace = {"fk": None, "solve": "solvers", "edit": "editing", "skin": "skinning"}[name]
    if namespace:
        assert isinstance(getattr(jaxik, namespace), types.ModuleType)


@pytest.mark.parametrize(
    "module, name, home",
    [
        ("jaxik.bspline", "fit_displacement", "jaxik.editing"),
        ("jaxik.editing", "load_layer", "jaxik.io"),
        ("jaxik.demo", "plot_edit_curves", "jaxik.viz"),
    ],
)
def test_a_name_with_a_new_home_says_where_it_lives(module, name, home):
    import importlib

    mod = importlib.import_module(module)
    with pytest.raises(ImportError, match=f"{home}.{name}"):
        exec(f"from {module} import {name}", {})
    assert getattr(importlib.import_module(home), name)
    with pytest.raises(AttributeError):
        mod.no_such_name  # noqa: B018
