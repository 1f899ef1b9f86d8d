"""The field dialect is validated against the MAVLink XML schema when it is generated.

pymavlink's mavgen validates with lxml (``validate=True`` in :mod:`adapters.mavlink_dialect`);
without lxml it only warns and skips the check, which is why lxml is a dependency.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from adapters.mavlink_dialect import DialectError, dialect_xml_path, load_dialect


def test_lxml_is_what_validates() -> None:
    from lxml import etree  # noqa: F401 - mavgen's validator
    from pymavlink.generator import mavgen

    assert mavgen.Opts("x", validate=True).validate


def test_a_dialect_the_schema_refuses_is_one_clear_error(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    bad = tmp_path / "field.xml"
    bad.write_text(dialect_xml_path().read_text().replace(
        'name="weight"', 'nam="weight"'), encoding="utf-8")
    with pytest.raises(DialectError, match="mavgen failed on .*field.xml: .*nam"):
        load_dialect(bad)


def test_the_shipped_dialect_validates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    mod = load_dialect(dialect_xml_path())
    assert {52500, 52501, 52502, 52503} <= set(mod.mavlink_map)
