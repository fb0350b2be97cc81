"""The suite's own layout: no test module imports another test module, and no benchmark
another benchmark. Shared helpers live in tests/support/ and benchmarks/support.py
(benchmarks/browser_scene.py for the browser benchmarks), shared fixtures in
tests/conftest.py (a test module imported by another runs its tests' module-level code
twice, and ties the two files together)."""
from __future__ import annotations

import ast
import functools
from pathlib import Path

TESTS = Path(__file__).resolve().parent
BENCHMARKS = TESTS.parent / "benchmarks"


def is_test_module(name: str, prefix: str = "test_") -> bool:
    """tests.test_x, test_x (as a top-level name) or .test_x: the last part starts with test_."""
    return name.rsplit(".", 1)[-1].startswith(prefix)


def imported_test_modules(path: Path, prefix: str = "test_", package: str = "tests") -> list[str]:
    """The modules named ``prefix``* (test modules; bench_ for benchmarks) that ``path``
    imports, as written (``import`` and ``from`` forms, at any depth)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if is_test_module(a.name, prefix)]
        elif isinstance(node, ast.ImportFrom):
            module = "." * node.level + (node.module or "")
            if node.module and is_test_module(node.module, prefix):
                found.append(module)
            elif node.module in (None, package):  # from tests import test_x / from . import test_x
                found += [f"{module}.{a.name}".replace("..", ".") for a in node.names if is_test_module(a.name, prefix)]
    return found


def test_no_test_module_imports_another():
    files = sorted(TESTS.glob("test_*.py")) + sorted((TESTS / "support").glob("*.py")) + [TESTS / "conftest.py"]
    assert len(files) > 20, files  # the glob found the suite
    offenders = {p.relative_to(TESTS.parent).as_posix(): imported_test_modules(p) for p in files}
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, ("test modules import other test modules (move the shared helpers to tests/support/, "
                           f"fixtures to tests/conftest.py): {offenders}")


def test_no_benchmark_imports_another():
    files = sorted(BENCHMARKS.glob("*.py"))
    assert len(files) > 10, files
    offenders = {p.name: imported_test_modules(p, "bench_", "benchmarks") for p in files}
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, ("benchmarks import other benchmarks (move what they share to benchmarks/support.py "
                           f"or benchmarks/browser_scene.py): {offenders}")


def test_the_check_sees_every_import_form(tmp_path):
    src = tmp_path / "test_example.py"
    src.write_text("import tests.test_a\nfrom tests.test_b import x\nfrom .test_c import y\nfrom tests import test_d\n"
                   "from . import test_e, support\nimport test_f as f\ndef g():\n    from tests.test_g import z\n"
                   "from tests.support.servers import ServerThread\nimport pytest\n")
    assert imported_test_modules(src) == ["tests.test_a", "tests.test_b", ".test_c", "tests.test_d", ".test_e",
                                        "test_f", "tests.test_g"]


NETNS_HELPERS = ("tests.support.netlab", "tests.support.webrtc_netns")
NETNS_FIXTURES = ("netns_webrtc",)


@functools.lru_cache(maxsize=None)  # asked once per collected case: parse each module once
def uses_network_namespaces(path: Path) -> bool:
    """Does the module import a helper that creates network namespaces?"""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                 [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names] if isinstance(node, ast.ImportFrom)
                 else [])
        if any(n in NETNS_HELPERS for n in names):
            return True
    return False


def test_every_case_that_makes_network_namespaces_runs_in_the_serial_stage(request):
    # Creating a veth makes every Chromium on the machine fail its loads (ERR_NETWORK_CHANGED),
    # so such cases must not run beside the parallel stage's browser cases (scripts/test.sh).
    # (The parallel stage deselects serial cases; an unmarked case that makes namespaces is
    # still collected there, and that is what this looks for.)
    items = request.session.items
    assert len(items) > 1, items
    offenders = sorted({
        item.nodeid for item in items
        if item.get_closest_marker("serial") is None
        and (any(f in item.fixturenames for f in NETNS_FIXTURES) or uses_network_namespaces(Path(item.fspath)))})
    assert not offenders, f"mark these pytest.mark.serial (they create network namespaces): {offenders}"


def test_the_namespace_check_sees_the_helpers(tmp_path):
    uses, plain = tmp_path / "test_a.py", tmp_path / "test_b.py"
    uses.write_text("from tests.support.netlab import ShapedLink\n")
    plain.write_text("from tests.support.servers import ServerThread\n")
    assert uses_network_namespaces(uses) and not uses_network_namespaces(plain)
    (tmp_path / "test_c.py").write_text("from tests.support import netlab\n")
    assert uses_network_namespaces(tmp_path / "test_c.py")
