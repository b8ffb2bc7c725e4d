"""The model registry on its own (a scripted loader, no trained bundle): what it tells clients
about versions that fail to load, and which versions it remembers."""

from __future__ import annotations

from pathlib import Path

import pytest

from bucketfill.core.errors import BundleError
from bucketfill.service.errors import ApiError
from bucketfill.service.registry import ModelRegistry


def _refusing_loader(path: Path) -> object:
    # what a bundle load reports: the absolute path of the file it could not read
    raise BundleError(f"{path / 'fill' / 'manifest.json'} is not valid JSON (truncated or "
                      "edited?): Expecting value: line 1 column 1 (char 0); see also "
                      "/opt/elsewhere/notes.txt")


def _versions(root: Path, *names: str) -> None:
    for v in names:
        (root / "excavator" / v).mkdir(parents=True)


def test_load_errors_name_files_relative_to_the_model_directory(tmp_path: Path) -> None:
    root = tmp_path / "models"
    _versions(root, "v0001")
    registry = ModelRegistry(root, loader=_refusing_loader)
    registry.load_all()
    (record,) = registry.versions("excavator")
    assert record.status == "invalid"
    assert record.error == ("excavator/v0001: excavator/v0001/fill/manifest.json is not valid "
                            "JSON (truncated or edited?): Expecting value: line 1 column 1 "
                            "(char 0); see also …/notes.txt")
    assert str(tmp_path) not in registry.not_ready_reason()


def test_a_reload_409_names_no_server_path(tmp_path: Path) -> None:
    root = tmp_path / "models"
    _versions(root, "v0001")
    registry = ModelRegistry(root, loader=_refusing_loader)
    with pytest.raises(ApiError) as err:
        registry.reload("excavator")
    assert err.value.status == 409
    assert err.value.message.startswith("excavator/v0001: excavator/v0001/fill/manifest.json ")
    assert str(tmp_path) not in err.value.message


def test_a_relative_model_directory_is_cut_off_as_well(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    _versions(Path("models"), "v0001")
    registry = ModelRegistry(Path("models"), loader=_refusing_loader)
    registry.load_all()
    (record,) = registry.versions("excavator")
    assert record.error is not None
    assert record.error.startswith("excavator/v0001: excavator/v0001/fill/manifest.json ")


def test_versions_deleted_from_disk_are_forgotten(tmp_path: Path) -> None:
    root = tmp_path / "models"
    _versions(root, "v0001", "v0002")
    registry = ModelRegistry(root, loader=_refusing_loader)
    registry.load_all()
    assert [r.version for r in registry.versions("excavator")] == ["v0002", "v0001"]
    (root / "excavator" / "v0002").rmdir()
    with pytest.raises(ApiError):
        registry.reload("excavator")
    assert [r.version for r in registry.versions("excavator")] == ["v0001"]
    (root / "excavator" / "v0001").rmdir()
    (root / "excavator").rmdir()
    registry.load_all()
    assert registry.versions("excavator") == []
