"""The field MAVLink dialect: generated from ``adapters/dialect/field.xml`` at first use.

The XML (which includes pymavlink's ``common.xml``) is the source of truth; the Python module
is generated with pymavlink's mavgen (MAVLink 2, Python 3) into a user cache folder,
``$XDG_CACHE_HOME/fieldgw/mavgen/<hash>/`` (``~/.cache`` by default), and imported from there.
The hash covers the dialect XML, every included XML and the pymavlink version, so a change of
either regenerates. Generation is safe when several processes start at once: each one writes
into a temporary folder and renames it into place atomically; the loser of the race discards
its copy and imports the winner's.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import re
import shutil
import sys
import tempfile
import threading
from importlib import resources
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import ModuleType

from adapters.errors import AdapterError

__all__ = ["load_dialect", "dialect_xml_path", "common_xml_dir", "cache_root", "DialectError",
           "MSG_FIELD_TERRAIN_PATCH", "MSG_FIELD_ROW_BOX", "MSG_FIELD_HOTSPOT"]

MSG_FIELD_TERRAIN_PATCH = 52500
MSG_FIELD_ROW_BOX = 52501
MSG_FIELD_HOTSPOT = 52502

_DIALECT = "field"
_lock = threading.Lock()
_loaded: ModuleType | None = None


class DialectError(AdapterError):
    """The dialect could not be generated or imported (a broken install, not wire data)."""


def dialect_xml_path() -> Path:
    """Path of the shipped dialect XML (``adapters/dialect/field.xml``)."""
    return Path(str(resources.files("adapters") / "dialect" / f"{_DIALECT}.xml"))


def common_xml_dir() -> Path:
    """The folder holding pymavlink's ``common.xml`` (and the files it includes).

    pymavlink installs either ``message_definitions/v1.0/`` or only ``dialects/v20/*.xml``.
    """
    import pymavlink

    base = Path(pymavlink.__file__).resolve().parent
    for cand in (base / "message_definitions" / "v1.0", base.parent / "message_definitions" / "v1.0",
                 base / "dialects" / "v20"):
        if (cand / "common.xml").is_file():
            return cand
    raise DialectError(f"pymavlink at {base} ships no common.xml (looked in "
                       "message_definitions/v1.0 and dialects/v20)")


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/fieldgw/mavgen`` (``~/.cache/fieldgw/mavgen``)."""
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "fieldgw" / "mavgen"


_INCLUDE = re.compile(rb"<include>\s*([^<\s]+)\s*</include>")


def _include_closure(xml: Path, search: Path) -> list[Path]:
    """The dialect XML and every file it includes (transitively), dialect first."""
    out: list[Path] = []
    todo = [xml]
    seen: set[str] = set()
    while todo:
        p = todo.pop(0)
        if p.name in seen:
            continue
        seen.add(p.name)
        out.append(p)
        for m in _INCLUDE.finditer(p.read_bytes()):
            name = m.group(1).decode()
            local = p.parent / name
            todo.append(local if local.is_file() else search / name)
    return out


def _pymavlink_version() -> str:
    try:
        return version("pymavlink")
    except PackageNotFoundError:  # pragma: no cover
        return "unknown"


def _digest(files: list[Path]) -> str:
    h = hashlib.sha256(_pymavlink_version().encode())
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _compiled(src: Path) -> None:
    """Compile the generated module into its ``__pycache__`` once, so that every process
    after imports bytecode (0.4-0.5 s of each start compiling the 1 MB source when Python
    writes no bytecode: ``PYTHONDONTWRITEBYTECODE``, a read-only cache). A cache that cannot
    be written only costs that time."""
    import py_compile

    cfile = importlib.util.cache_from_source(str(src))
    if Path(cfile).is_file():
        return
    with contextlib.suppress(OSError, py_compile.PyCompileError):
        py_compile.compile(str(src), cfile=cfile, doraise=True)


def _generate(files: list[Path], dest: Path) -> None:
    """Run mavgen into a temporary sibling of ``dest`` and rename it into place."""
    from pymavlink.generator import mavgen

    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".gen-", dir=dest.parent))
    try:
        src = tmp / "xml"
        src.mkdir()
        for f in files:
            shutil.copyfile(f, src / f.name)
        out = tmp / "out"
        out.mkdir()
        opts = mavgen.Opts(str(out / _DIALECT), wire_protocol="2.0", language="Python3",
                           validate=True)
        log = io.StringIO()
        try:
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                ok = mavgen.mavgen(opts, [str(src / files[0].name)])
        except SystemExit as e:          # mavgen's schema check (lxml) exits with the reason
            ok = False
            if isinstance(e.code, str):
                log.write(" ".join(e.code.split()) + "\n")
        if ok is False or not (out / f"{_DIALECT}.py").is_file():
            last = [ln for ln in log.getvalue().splitlines() if "ERROR" in ln or "rror" in ln]
            why = last[-1] if last else "no output written"
            for f in files:              # name the files, not their temporary copies
                why = why.replace(str(src / f.name), str(f))
            raise DialectError(f"mavgen failed on {files[0]}: {why}")
        (out / "SOURCE").write_text("\n".join(str(f) for f in files) + "\n")
        try:
            os.rename(out, dest)
        except OSError:
            if not (dest / f"{_DIALECT}.py").is_file():
                raise
            # another process won the race: use its copy
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def load_dialect(xml: Path | None = None) -> ModuleType:
    """The generated pymavlink module of the field dialect (generated and cached on first use).

    Parameters
    ----------
    xml : Path, optional
        Another dialect XML (tests); default the shipped ``field.xml``.

    Returns
    -------
    module
        A pymavlink dialect module (``MAVLink`` class, ``mavlink_map``, ``MAVLink_*_message``).

    Raises
    ------
    DialectError
        If mavgen fails or the cache folder cannot be written.
    """
    global _loaded
    if xml is None and _loaded is not None:
        return _loaded
    with _lock:
        if xml is None and _loaded is not None:
            return _loaded
        path = xml or dialect_xml_path()
        try:
            files = _include_closure(path, common_xml_dir())
            key = _digest(files)
            dest = cache_root() / key
            if not (dest / f"{_DIALECT}.py").is_file():
                _generate(files, dest)
        except OSError as e:
            raise DialectError(f"cannot generate the MAVLink dialect from {path} into "
                               f"{cache_root()}: {e.strerror or e}") from None
        name = f"fieldgw_mavlink_{_DIALECT}_{key}"
        if name in sys.modules:
            mod = sys.modules[name]
        else:
            _compiled(dest / f"{_DIALECT}.py")
            spec = importlib.util.spec_from_file_location(name, dest / f"{_DIALECT}.py")
            if spec is None or spec.loader is None:  # pragma: no cover
                raise DialectError(f"cannot import {dest / (_DIALECT + '.py')}")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[name] = mod
            spec.loader.exec_module(mod)
        if xml is None:
            _loaded = mod
        return mod
