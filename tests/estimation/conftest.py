"""Run this room's tests with single-threaded BLAS.

The matrices here are small (n <= 360); multi-threaded OpenBLAS on a loaded machine spends
more time synchronizing its threads than computing (seen: 30x slower). The setting is
restored after the tests of this folder.
"""

from __future__ import annotations

import ctypes
import glob
import os
from collections.abc import Iterator

import numpy as np
import pytest
import scipy


def _openblas_handles() -> list[tuple[ctypes.CDLL, str]]:
    found = []
    for package, symbol in (
        (np, "scipy_openblas_{}_num_threads64_"),
        (scipy, "scipy_openblas_{}_num_threads"),
    ):
        folder = os.path.join(
            os.path.dirname(package.__file__), os.pardir, f"{package.__name__}.libs"
        )
        for path in glob.glob(os.path.join(folder, "*openblas*")):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            if hasattr(lib, symbol.format("set")) and hasattr(lib, symbol.format("get")):
                found.append((lib, symbol))
    return found


@pytest.fixture(scope="package", autouse=True)
def _single_threaded_blas() -> Iterator[None]:
    handles = _openblas_handles()
    before = [getattr(lib, sym.format("get"))() for lib, sym in handles]
    for lib, sym in handles:
        getattr(lib, sym.format("set"))(1)
    yield
    for (lib, sym), count in zip(handles, before, strict=True):
        getattr(lib, sym.format("set"))(count)
