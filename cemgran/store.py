"""Run store: HDF5 files with provenance, written atomically.

Every file a stage writes goes through :func:`atomic_h5` (or :func:`atomic_write_text`):
the data are written to a temporary file beside the target and renamed over it only
when complete, so a crash or a kill never leaves a half-written file that a later
stage would trust. Root attributes carry the provenance of :func:`provenance`.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from . import __version__

PACKAGE_DIR = Path(__file__).resolve().parent


def digest(obj: Any) -> str:
    """A stable sha256 of a JSON-serialisable object (config sections, program text)."""
    if isinstance(obj, (bytes, str)):
        data = obj.encode() if isinstance(obj, str) else obj
    else:
        data = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(data).hexdigest()


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """The git revision of the package source ("unknown" outside a checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PACKAGE_DIR, text=True,
                             capture_output=True, timeout=10)
        rev = out.stdout.strip()
        if out.returncode != 0 or not rev:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=PACKAGE_DIR, text=True, capture_output=True, timeout=10)
        return rev + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.lru_cache(maxsize=1)
def freefem_version() -> str:
    """FreeFEM's self-reported version and the Debian package version, or "missing"."""
    exe = shutil.which("FreeFem++")
    if exe is None:
        return "missing"
    parts = []
    try:
        out = subprocess.run([exe, "-nw", "-v", "1", "-check_plugin", ""], text=True,
                             capture_output=True, timeout=30)
        m = re.search(r"FreeFem\+\+ v([\w.\-]+)", out.stdout + out.stderr)
        if m:
            parts.append(f"v{m.group(1)}")
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f", "${Version}", "freefem++"], text=True,
                             capture_output=True, timeout=10)
        if out.returncode == 0 and out.stdout:
            parts.append(f"debian {out.stdout.strip()}")
    except (OSError, subprocess.SubprocessError):
        pass
    return " ".join(parts) or "unknown"


@functools.lru_cache(maxsize=1)
def gmsh_version() -> str:
    """The gmsh Python module's version, or "missing"."""
    try:
        import gmsh

        return str(gmsh.__version__)
    except Exception:  # noqa: BLE001 - any import failure means no gmsh
        return "missing"


def provenance(config: Any = None, program_hash: str | None = None,
               **extra: Any) -> dict[str, str]:
    """The provenance attributes every file carries.

    Parameters
    ----------
    config : RunConfig, optional
        Written in full as TOML, with its seed.
    program_hash : str, optional
        sha256 of the rendered FreeFEM program that produced the data.
    **extra
        More attributes (stringified).
    """
    attrs = {
        "cemgran_version": __version__,
        "git_revision": git_revision(),
        "freefem_version": freefem_version(),
        "gmsh_version": gmsh_version(),
        "python_version": platform.python_version(),
        "numpy_version": np.__version__,
        "h5py_version": h5py.__version__,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "host": platform.node(),
    }
    if config is not None:
        attrs["config_toml"] = config.to_toml()
        attrs["seed"] = str(config.packing.seed)
        attrs["run_name"] = config.name
    if program_hash is not None:
        attrs["program_sha256"] = program_hash
    attrs.update({k: str(v) for k, v in extra.items()})
    return attrs


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextlib.contextmanager
def atomic_h5(path: str | Path, provenance_attrs: dict | None = None) -> Iterator[h5py.File]:
    """Open an HDF5 file for writing that appears at ``path`` only when complete.

    Parameters
    ----------
    path : path-like
        Final location; replaced atomically (``os.replace``) on success.
    provenance_attrs : dict, optional
        Root attributes (usually from :func:`provenance`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        with h5py.File(tmp, "w") as f:
            for key, value in (provenance_attrs or {}).items():
                f.attrs[key] = value
            yield f
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write a text file atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_attrs(path: str | Path, group: str = "/") -> dict[str, Any]:
    """The attributes of ``group`` in an HDF5 file, as plain Python values."""
    with h5py.File(path, "r") as f:
        return {k: (v.item() if isinstance(v, np.generic) else v)
                for k, v in f[group].attrs.items()}


def require_file(path: str | Path, producer: str) -> Path:
    """``path`` if it exists, else a FileNotFoundError saying which command makes it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run `{producer}` first")
    return path


# ----------------------------------------------------------------------------- units, axes

STRESS_SIGN = "tension positive"
"""The sign convention of every stress a cemgran HDF5 file holds (root attribute
``stress_sign``): continuum mechanics, a normal stress is positive in tension. The paper's
macroscopic stress σ_macro = F/L (positive in compression) is ``-curve/stress`` of
``loading.h5`` (:func:`macro_stress`)."""


def set_units(obj: h5py.Dataset | h5py.Group, units: str, **more: str) -> None:
    """Write the ``units`` attribute (the one name cemgran files use) and more attributes.

    Parameters
    ----------
    obj : h5py Dataset or Group
    units : str
        The unit, e.g. ``"MPa"``, ``"us"``, ``"mm"``, ``"1"`` for a dimensionless fraction.
    **more : str
        Other attributes (``long_name``, ``description``...).
    """
    obj.attrs["units"] = units
    for key, value in more.items():
        obj.attrs[key] = value


def attach_axes(ds: h5py.Dataset, *scales: h5py.Dataset | None) -> None:
    """Attach HDF5 dimension scales to the dimensions of ``ds``, in order (None: none).

    Each scale is made one (``make_scale``, named after its dataset) if it is not yet, and
    the dimension is labelled with that name, so h5py and xarray (``engine="h5netcdf"``)
    users see named axes: ``curve/stress`` against ``strain``, ``traces`` against
    ``receiver`` and ``time``.
    """
    if len(scales) > ds.ndim:
        raise ValueError(f"{ds.name}: {len(scales)} scales for {ds.ndim} dimensions")
    for dim, scale in enumerate(scales):
        if scale is None:
            continue
        if scale.shape != (ds.shape[dim],):
            raise ValueError(f"{ds.name}: dimension {dim} has {ds.shape[dim]} entries but the "
                             f"scale {scale.name} has shape {scale.shape}")
        name = scale.name.rsplit("/", 1)[-1]
        if not scale.is_scale:
            scale.make_scale(name)
        ds.dims[dim].attach_scale(scale)
        ds.dims[dim].label = name


def macro_stress(f: h5py.File) -> np.ndarray:
    """σ_macro = F/L of an open ``loading.h5``, MPa, positive in compression (the paper's).

    Files with the root attribute ``stress_sign = "tension positive"`` (:data:`STRESS_SIGN`)
    store ``curve/stress`` tension positive; files written before that attribute stored
    σ_macro itself.
    """
    stress = np.asarray(f["curve/stress"][()], dtype=float)
    sign = f.attrs.get("stress_sign", "compression positive")
    if isinstance(sign, bytes):
        sign = sign.decode()
    if sign == STRESS_SIGN:
        return -stress
    if sign == "compression positive":
        return stress
    raise ValueError(f"{f.filename}: stress_sign = {sign!r} is unknown; allowed: "
                     f"{STRESS_SIGN!r} or 'compression positive'")
