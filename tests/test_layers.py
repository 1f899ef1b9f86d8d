"""The dependency direction of STYLE.md holds: planner is pure; nothing imports gateway or
sitl_mocks except the entry points (gateway/cli/*.py) and tests."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IO_MODULES = {"socket", "asyncio", "zenoh", "pymavlink", "mcap", "subprocess", "threading",
              "time", "random", "selectors", "mavsdk", "foxglove"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def test_planner_is_pure():
    for p in (ROOT / "planner").glob("*.py"):
        bad = _imports(p) & (IO_MODULES | {"adapters", "gateway", "sitl_mocks"})
        assert not bad, f"{p.name} imports {bad}"


def test_adapters_do_not_import_gateway_or_mocks():
    for p in (ROOT / "adapters").glob("*.py"):
        bad = _imports(p) & {"gateway", "sitl_mocks"}
        assert not bad, f"{p.name} imports {bad}"


def test_only_entry_points_import_the_mocks():
    for pkg in ("planner", "adapters", "sitl_mocks"):
        for p in (ROOT / pkg).glob("*.py"):
            assert "gateway" not in _imports(p), f"{pkg}/{p.name} imports gateway"
    for p in (ROOT / "gateway").rglob("*.py"):
        if "sitl_mocks" in _imports(p):
            assert p.parent.name == "cli", f"{p.relative_to(ROOT)} imports sitl_mocks"
