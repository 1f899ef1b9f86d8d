"""The package as users install it: a wheel (``pip install .``, not ``-e``) in a fresh venv.

The source is copied to a temporary folder (no ``build/`` left in the checkout, no stale files
from an earlier build), built with ``pip wheel . --no-deps``, and installed with ``--no-deps``
into a new venv whose own site-packages come first; a ``.pth`` line adds the development
venv's site-packages after it for the heavy dependencies (numpy, zenoh, ortools, ...). Its
editable finder is *not* run (``.pth`` files of a path added that way are not processed), and
the commands run outside the checkout, so ``gateway`` can only come from the wheel, which
the test asserts.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

# the wheel and its venv are built once (a module fixture): every test here on one worker
pytestmark = pytest.mark.xdist_group("wheel")

ROOT = Path(__file__).resolve().parent.parent
SECURE_FILES = {"credentials.txt", "gateway.json5", "make-certs.sh", "ugv1.json5",
                "ugv2.json5", "zenoh-router.json5", "monitor.json5"}
_IGNORE = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "runs",
                                 "demo-out", "__pycache__", ".mypy_cache", ".ruff_cache",
                                 ".pytest_cache", ".hypothesis", "*.mcap", "tests", "bench")


@dataclass
class Installed:
    venv: Path
    python: Path
    fieldgw: Path
    work: Path

    def run(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        return subprocess.run(list(args), cwd=self.work, capture_output=True, text=True,
                              timeout=timeout, env=env, stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Installed]:
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    shutil.copytree(ROOT, src, ignore=_IGNORE, symlinks=True)
    dist = base / "dist"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "-q",
                        "-w", str(dist)], cwd=src, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = dist.glob("fieldgw-*.whl")
    env_dir = base / "venv"
    venv.EnvBuilder(with_pip=False, symlinks=True).create(env_dir)
    py = env_dir / "bin" / "python"
    purelib = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig."
                                   "get_paths()['purelib'])"], capture_output=True, text=True,
                                  check=True).stdout.strip())
    dev_site = sysconfig.get_paths()["purelib"]
    (purelib / "_fieldgw_dev_deps.pth").write_text(dev_site + "\n", encoding="utf-8")
    r = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q",
                        str(whl)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    work = base / "work"
    work.mkdir()
    yield Installed(env_dir, py, env_dir / "bin" / "fieldgw", work)


def test_the_package_comes_from_the_wheel(installed: Installed) -> None:
    r = installed.run(str(installed.python), "-c",
                      "import gateway, adapters, planner, sitl_mocks; "
                      "print(gateway.__file__); print(adapters.__file__)")
    assert r.returncode == 0, r.stderr
    for line in r.stdout.split():
        assert str(installed.venv) in line and str(ROOT) not in line, r.stdout


def test_version_and_help(installed: Installed) -> None:
    r = installed.run(str(installed.fieldgw), "--version")
    assert r.returncode == 0, r.stderr
    assert "0.1.0" in r.stdout + r.stderr
    r = installed.run(str(installed.fieldgw), "demo", "--help")
    assert r.returncode == 0 and "--secure" in r.stdout, r.stderr
    r = installed.run(str(installed.fieldgw), "status", "--help")
    assert r.returncode == 0 and "--connect" in r.stdout, r.stderr


def test_packaged_secure_profile_is_found_and_works(installed: Installed) -> None:
    """What ``fieldgw demo --secure`` needs from the package: the profile's files (found by
    importlib.resources in site-packages), the certificate script that runs, and a router
    config that a router opens with the certificates it wrote."""
    if shutil.which("openssl") is None:
        pytest.skip("needs openssl")
    code = ("import sys; from pathlib import Path; from gateway.cli import demo; "
            "print(demo._SECURE_EXAMPLE); "
            "sec = demo.prepare_secure(Path('out'), ['ugv1', 'ugv2', 'ugv3']); print(sec)")
    r = installed.run(str(installed.python), "-c", code)
    assert r.returncode == 0, r.stderr[-2000:]
    packaged, sec = (Path(x) for x in r.stdout.split())
    assert str(installed.venv) in str(packaged), packaged
    assert {p.name for p in packaged.iterdir()} >= SECURE_FILES
    sec = installed.work / sec
    for name in ("ca.pem", "router.pem", "gateway.pem", "ugv3.pem", "ugv3-key.pem", "monitor.pem"):
        assert (sec / "certs" / name).is_file(), name
    assert (sec / "ugv3.json5").is_file()
    # the packaged router config opens (mutual TLS files found, ACL accepted by zenoh)
    from tests.procs import free_tcp_port, start, stop

    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    router = start([str(installed.python), "-m", "sitl_mocks.zenoh_router", "--listen", ep,
                    "--config", str(sec / "zenoh-router.json5")], "READY", 30)
    stop(router)


def test_the_packaged_profile_is_the_one_readers_see() -> None:
    """examples/secure points at the packaged copy (one source of truth)."""
    ex = ROOT / "examples" / "secure"
    packaged = ROOT / "gateway" / "data" / "secure"
    assert ex.resolve() == packaged.resolve()
    assert {p.name for p in packaged.iterdir()} >= SECURE_FILES


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_secure_demo_from_the_wheel(installed: Installed) -> None:
    """The whole ``fieldgw demo --secure`` from the installed wheel (router, mutual TLS,
    user/password, access control) covers the field."""
    if shutil.which("openssl") is None:
        pytest.skip("needs openssl")
    r = installed.run(str(installed.fieldgw), "demo", "--secure", "--scenario", "none",
                      "--out", "demo-secure", "--timeout", "150", "--speedup", "8",
                      "--route-budget", "0.5", timeout=240)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    assert "covered" in r.stdout
