"""Test-wide settings: single-threaded BLAS (see core/blas.py)."""

from core.blas import single_threaded_blas

single_threaded_blas()
