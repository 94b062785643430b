"""Building blocks of the batch kernels' LLVM IR (``llvmkernels``, ``llvmclassify``): a counted
loop, an indexed load, and an exponential that LLVM can vectorise.

Why an exponential of our own: ``llvm.exp`` becomes a call of the C library's ``exp`` per value
(about 10 ns on this project's machine), and the free-running model (36 Gaussians a sample) and
the classifier (50) spend most of their time there. :func:`emit_exp` is straight-line arithmetic
(a Cody-Waite reduction by ln 2, the Taylor polynomial of degree 13 by Horner's rule with fused
multiply-adds, the power of two put together from its bits), which the loop vectoriser turns
into 4-wide AVX2 code: 2-5x faster. Measured against numpy's ``exp`` on 3 million values in
[-745, 709]: at most 1 ulp apart, 94 % equal; 0, +-inf and NaN as numpy gives them, results
below 2**-1022 rounded as subnormals. The numpy reference paths keep numpy's ``exp``: the
kernels agree with them to round-off (tests/diagnosis/test_kernels.py, within 1e-12).
"""

from __future__ import annotations

import math
from typing import Any


def loop(b: Any, start: Any, stop: Any, body: Any, name: str) -> None:
    """for i in range(start, stop): body(b, i), with an i64 counter."""
    from llvmlite import ir

    i64 = ir.IntType(64)
    pre = b.block
    cond = b.append_basic_block(name + ".cond")
    inner = b.append_basic_block(name + ".body")
    done = b.append_basic_block(name + ".end")
    b.branch(cond)
    b.position_at_end(cond)
    i = b.phi(i64, name + ".i")
    i.add_incoming(start, pre)
    b.cbranch(b.icmp_signed("<", i, stop), inner, done)
    b.position_at_end(inner)
    body(b, i)
    i.add_incoming(b.add(i, ir.Constant(i64, 1)), b.block)
    b.branch(cond)
    b.position_at_end(done)


def at(b: Any, ptr: Any, idx: Any) -> Any:
    """ptr[idx]."""
    return b.load(b.gep(ptr, [idx]))


# the reduction's constants: ln 2 in two parts (the high one with zeros in its low bits, so that
# k * LN2_HI is exact for |k| < 2**11), 1 / ln 2, and the range kept finite before the reduction
LN2_HI, LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10
LOG2E = 1.4426950408889634
X_MAX, X_MIN = 709.8, -745.5  # exp(709.8) overflows, exp(-745.5) is 0 in float64
MAGIC = 6755399441055744.0  # 1.5 * 2**52: an integer k in [-2**51, 2**51] + MAGIC has k in its
MAGIC_BITS = 0x4338000000000000  # low bits (the float-to-integer step AVX2 lacks, done by adds)
TAYLOR_DEGREE = 13  # |r| <= ln 2 / 2: the first term left out is 2e-18 of the value


def emit_exp(mod: Any, b: Any, x: Any) -> Any:
    """exp(x) for a double ``x``, as straight-line IR (see the module docstring)."""
    from llvmlite import ir

    dbl, i64 = ir.DoubleType(), ir.IntType(64)

    def c(v: float) -> Any:
        return ir.Constant(dbl, v)

    rint = mod.declare_intrinsic("llvm.rint", [dbl])
    floor = mod.declare_intrinsic("llvm.floor", [dbl])
    fma = mod.declare_intrinsic("llvm.fma", [dbl, dbl, dbl])
    nan = b.fcmp_unordered("uno", x, x)
    xc = b.select(b.fcmp_ordered(">", x, c(X_MAX)), c(X_MAX), x)
    xc = b.select(b.fcmp_ordered("<", xc, c(X_MIN)), c(X_MIN), xc)
    xc = b.select(
        nan, c(0.0), xc
    )  # the integer steps below stay defined; NaN comes back at the end
    k = b.call(rint, [b.fmul(xc, c(LOG2E))])
    r = b.fsub(b.fsub(xc, b.fmul(k, c(LN2_HI))), b.fmul(k, c(LN2_LO)))
    p = c(1.0 / math.factorial(TAYLOR_DEGREE))
    for j in range(TAYLOR_DEGREE - 1, -1, -1):
        p = b.call(fma, [p, r, c(1.0 / math.factorial(j))])
    # 2**k as two factors 2**k1 * 2**k2 (k1 = floor(k / 2)): each stays a normal number down to
    # k = -1076, so that results below 2**-1022 round as subnormals instead of flushing to 0
    k1 = b.call(floor, [b.fmul(k, c(0.5))])

    def pow2(kf: Any) -> Any:
        bits = b.sub(b.bitcast(b.fadd(kf, c(MAGIC)), i64), ir.Constant(i64, MAGIC_BITS))
        return b.bitcast(b.shl(b.add(bits, ir.Constant(i64, 1023)), ir.Constant(i64, 52)), dbl)

    y = b.fmul(b.fmul(p, pow2(k1)), pow2(b.fsub(k, k1)))
    return b.select(nan, x, y)
