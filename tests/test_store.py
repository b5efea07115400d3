"""Run store: atomic writes and provenance."""

import h5py
import numpy as np
import pytest

from cemgran.config import preset
from cemgran.store import atomic_h5, atomic_write_text, digest, provenance, read_attrs


def test_atomic_h5_leaves_nothing_when_interrupted(tmp_path):
    path = tmp_path / "x.h5"
    with pytest.raises(RuntimeError):
        with atomic_h5(path) as f:
            f["a"] = np.arange(3)
            raise RuntimeError("crash in the middle")
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_h5_replaces_old_file_only_when_complete(tmp_path):
    path = tmp_path / "x.h5"
    with atomic_h5(path) as f:
        f["a"] = np.arange(3)
    with pytest.raises(KeyError):
        with atomic_h5(path) as f:
            f["a"] = np.arange(5)
            raise KeyError("boom")
    with h5py.File(path) as f:
        assert f["a"].shape == (3,)  # the old, complete file survives


def test_provenance_carries_config_seed_versions(tmp_path):
    cfg = preset("small")
    attrs = provenance(cfg, program_hash="abc", stage="pack")
    for key in ("cemgran_version", "git_revision", "freefem_version", "gmsh_version",
                "config_toml", "seed", "program_sha256", "stage"):
        assert key in attrs
    assert attrs["seed"] == str(cfg.packing.seed)
    with atomic_h5(tmp_path / "p.h5", attrs) as f:
        f["x"] = 1.0
    back = read_attrs(tmp_path / "p.h5")
    assert back["config_toml"] == cfg.to_toml()
    assert back["program_sha256"] == "abc"


def test_digest_is_stable_and_order_free():
    assert digest({"a": 1, "b": [1, 2]}) == digest({"b": [1, 2], "a": 1})
    assert digest({"a": 1}) != digest({"a": 2})


def test_atomic_write_text(tmp_path):
    p = atomic_write_text(tmp_path / "d" / "t.txt", "hello")
    assert p.read_text() == "hello"
