"""Writes the .npy fixtures used by tests/npy.rs with NumPy itself.

Run from this directory:  python3 make_fixtures.py
The files are committed, so the tests need no Python.
"""
import numpy as np

# C order float32, written by np.save (format 1.0): the Rust writer must
# produce exactly these bytes.
np.save("f4_c.npy", (np.arange(24, dtype="<f4") * 0.5).reshape(2, 3, 4))
# Fortran order float64.
np.save("f8_fortran.npy", np.asfortranarray(np.arange(6, dtype="<f8").reshape(2, 3) + 0.25))
# Big-endian float32.
np.save("f4_be.npy", np.arange(5, dtype=">f4") - 2.0)
# uint8 images [N, T, H, W, 3], written by np.save.
np.save("u1_images.npy", (np.arange(2 * 3 * 4 * 5 * 3) % 251).astype(np.uint8).reshape(2, 3, 4, 5, 3))
# 0-d array.
np.save("f4_scalar.npy", np.array(3.5, dtype="<f4"))
# Format versions 2.0 and 3.0.
for v in (2, 3):
    with open(f"f4_v{v}.npy", "wb") as f:
        np.lib.format.write_array(f, np.arange(6, dtype="<f4").reshape(3, 2), version=(v, 0))
# An unsupported dtype (int32), for the error path.
np.save("i4.npy", np.arange(4, dtype="<i4"))
