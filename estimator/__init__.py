"""Estimator kernels: fixed-size, Numba-compiled ESKF, iterated ESKF, InEKF, MEKF and UKF-M over flat arrays.

Pure numerics: no I/O, no clocks, no sockets. Time arrives as integer microseconds in the
arguments. May import numpy and numba only -- never ``links``, ``firmware_sim``, ``hil`` or
``tools`` (enforced by an import-linter contract in the test suite). Conventions: CONVENTIONS.md.

Kernel cache. numba's on-disk cache (``cache=True``) checks only the modification time of the file
that holds a kernel, not of the files whose functions it calls and inlines: after an edit of, say,
``update.py`` (or a ``git pull``), a cached ESKF kernel would keep the old code, and one whose callee
moved to another module fails to load. So unless ``NUMBA_CACHE_DIR`` is set, the cache lives in
``.numba_cache/<digest>/`` beside this package, where the digest covers every source file of the
package: any change to the estimator's code starts a fresh cache, and switching back finds the old one.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def kernel_cache_dir(package_dir: Path | None = None) -> Path:
    """The cache folder for the kernels of ``package_dir`` (default: this package), keyed by its sources.

    The digest is SHA-256 over each ``*.py`` file's path (relative, POSIX) and bytes, in sorted order.
    """
    here = Path(package_dir) if package_dir is not None else Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(here.rglob("*.py")):
        if "__pycache__" in p.parts:
            continue
        h.update(p.relative_to(here).as_posix().encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    return here.parent / ".numba_cache" / h.hexdigest()[:16]


def _use_keyed_cache() -> None:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return                      # the user's choice wins
    from numba.core import config  # read when each kernel is decorated, i.e. after this runs

    config.CACHE_DIR = str(kernel_cache_dir())


_use_keyed_cache()
