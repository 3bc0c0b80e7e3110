"""torch's own BLAS product, callable from compiled kernels: a whole layer's gathers, products and scatters in
one call per task, without going back to Python between an offset's pieces.

torch's x86-64 wheels carry MKL inside ``libtorch_cpu.so`` and export its Fortran ``sgemm_`` / ``dgemm_``.
The kernels call the very routine ``torch.mm`` calls, with the same arguments, so a product has the same bits
as ``torch.mm`` on the same rows (tested). The address is a run-time argument, not a constant of the compiled
code, so the kernels stay in numba's cache. Where the symbol is missing (another BLAS build), ``GEMM`` has no
entry for the dtype and the engine keeps its per-chunk ``torch.mm`` path.

Inside ``engine_threads()`` torch, hence MKL, runs on one thread, so concurrent calls from the engine's
workers are independent single-threaded products.
"""

from __future__ import annotations

import ctypes
import os

import numba
import torch
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

_JIT = dict(cache=True, nogil=True)
_LIBRARIES = ("libtorch_cpu.so", "libtorch_cpu.dylib")


def _address(name: str) -> int | None:
    folder = os.path.join(os.path.dirname(torch.__file__), "lib")
    for library in _LIBRARIES:
        path = os.path.join(folder, library)
        if not os.path.exists(path):
            continue
        try:
            function = getattr(ctypes.CDLL(path), name)
        except (OSError, AttributeError):
            continue
        return ctypes.cast(function, ctypes.c_void_p).value
    return None


#: Address of the Fortran GEMM for each dtype torch's library exports.
GEMM: dict[torch.dtype, int] = {
    dtype: address
    for dtype, address in ((torch.float32, _address("sgemm_")), (torch.float64, _address("dgemm_")))
    if address
}


@intrinsic
def _call_fortran_gemm(typingctx, function, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc):
    """Call the GEMM at address ``function``; every argument is an address (Fortran passes by reference)."""
    signature = types.void(function, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)

    def codegen(context, builder, sig, args):
        pointer = ir.IntType(8).as_pointer()
        gemm_type = ir.FunctionType(ir.VoidType(), [pointer] * 13)
        gemm = builder.inttoptr(args[0], gemm_type.as_pointer())
        builder.call(gemm, [builder.inttoptr(value, pointer) for value in args[1:]])
        return context.get_dummy_value()

    return signature, codegen


@numba.njit(**_JIT)
def gemm_rows(function, a, w, c, rows, sizes, scalars):
    """``c[:rows] = a[:rows] @ w`` for C-ordered ``a`` (>= rows, k), ``w`` (k, n), ``c`` (>= rows, n).

    Row-major products are column-major ones transposed: ``c.T = w.T @ a.T`` with no transposition flag, as
    torch hands a row-major ``torch.mm`` to BLAS. ``sizes`` (7,) int32 and ``scalars`` (2,) of the dtype are
    the caller's scratch for the by-reference arguments; ``sizes[6]`` holds the flag 'N' (its first byte on a
    little-endian CPU).
    """
    k, n = w.shape
    sizes[0], sizes[1], sizes[2], sizes[3], sizes[4], sizes[5], sizes[6] = n, rows, k, n, k, n, 78
    scalars[0], scalars[1] = 1.0, 0.0
    no_transpose = sizes[6:].ctypes.data
    _call_fortran_gemm(
        function,
        no_transpose,
        no_transpose,
        sizes[0:].ctypes.data,
        sizes[1:].ctypes.data,
        sizes[2:].ctypes.data,
        scalars[0:].ctypes.data,
        w.ctypes.data,
        sizes[3:].ctypes.data,
        a.ctypes.data,
        sizes[4:].ctypes.data,
        scalars[1:].ctypes.data,
        c.ctypes.data,
        sizes[5:].ctypes.data,
    )
