"""NVIDIA Warp kernels of sdt6d-warp, installed as `sdt6d_warp.kernels`.

One module per operation, so that a test or a user compiles only the kernels it needs:
Warp builds a whole Python module at once on first launch. Kernels take inputs first and
outputs last. Bookkeeping kernels (hashing, maps, counting) are compiled without backward.
Import them only as `sdt6d_warp.kernels.<op>`: a Warp module imported under two names is
built twice and its structs do not match.
"""
