"""Inputs of the ingest tests."""

from __future__ import annotations

import numpy as np


def lying_npy(path, shape=(10**12, 3)):
    """A 128-byte .npy whose header claims ``shape`` of float64 (8 × 3 × 10¹² bytes), with no data at all."""
    header = {"descr": "<f8", "fortran_order": False, "shape": shape}
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
    return path
