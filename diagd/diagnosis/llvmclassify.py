"""The fault classifier over a batch, with its output filter, as one compiled loop (LLVM IR,
built into ``llvmkernels``' module).

The numpy reference is ``FaultClassifier.predict_raw`` (the Gaussians as two matrix products
and numpy's ``exp``) followed by eq. 8 on its outputs (``batchrun._one_start``). Here a row at a
time: the inputs (normalised to a direction when the classifier takes one), the 50 Gaussians
with ``llvmmath.emit_exp``, the outputs, and their filter, without the (N, 50) temporaries.
Equal to the reference to round-off (the sums are taken in another order than BLAS takes them;
the exponential is within 1 ulp of numpy's): tests/diagnosis/test_kernels.py, within 1e-12.
"""

from __future__ import annotations

from typing import Any

from diagd.diagnosis.llvmmath import at, emit_exp, loop

N_INPUTS = 3  # the filtered residuals (speed, pressure, temperature)
N_TERMS = 2 * N_INPUTS + 1  # a Gaussian's exponent is M [x*x, x, 1]
MIN_NORM = 1e-12  # as FaultClassifier._inputs


def add_classify_function(mod: Any) -> None:
    """Add ``classify`` to the module ``mod``:

    void classify(double* er, i64 n, double* inv, i64 direction, double* MT, i64 k,
                  double* Gt, i64 c, double* bias, double fx, double* co0, double* out,
                  double* a)

    ``er`` (n, 3) filtered residuals; ``inv`` (3) the reciprocals of the input scales (used
    when ``direction``: the input is then ``er * inv`` divided by its norm); ``MT`` (7, k) the
    exponents' matrix transposed; ``Gt`` (c, k) the output weights; ``bias`` (c);
    ``fx`` eq. 8's X; ``co0`` (c) the filter's state before row 0; ``out`` (n, c) the filtered
    outputs; ``a`` (k) work space.
    """
    from llvmlite import ir

    dbl, i64 = ir.DoubleType(), ir.IntType(64)
    pd = dbl.as_pointer()
    zero, d0, d1 = ir.Constant(i64, 0), ir.Constant(dbl, 0.0), ir.Constant(dbl, 1.0)
    fnty = ir.FunctionType(ir.VoidType(), [pd, i64, pd, i64, pd, i64, pd, i64, pd, dbl, pd, pd, pd])
    f = ir.Function(mod, fnty, "classify")
    for arg in f.args:
        if isinstance(arg.type, ir.PointerType):  # distinct arrays: loads and stores reorder
            arg.add_attribute("noalias")
    er, n, inv, direction, MT, k, Gt, c, bias, fx, co0, out, a = f.args
    b = ir.IRBuilder(f.append_basic_block("entry"))
    sqrt = mod.declare_intrinsic("llvm.sqrt", [dbl])
    yf = b.fsub(d1, fx)
    is_dir = b.icmp_signed("!=", direction, zero)
    acc = b.alloca(dbl)  # a running sum (in the entry block: a register after mem2reg)

    def row(b: Any, r: Any) -> Any:
        base = b.mul(r, ir.Constant(i64, N_INPUTS))
        e = [at(b, er, b.add(base, ir.Constant(i64, j))) for j in range(N_INPUTS)]
        s = [b.fmul(e[j], at(b, inv, ir.Constant(i64, j))) for j in range(N_INPUTS)]
        sq = b.fadd(b.fadd(b.fmul(s[0], s[0]), b.fmul(s[1], s[1])), b.fmul(s[2], s[2]))
        nrm = b.call(sqrt, [sq])
        nrm = b.select(b.fcmp_ordered(">", ir.Constant(dbl, MIN_NORM), nrm),
                       ir.Constant(dbl, MIN_NORM), nrm)  # fmt: skip
        x = [b.select(is_dir, b.fdiv(s[j], nrm), e[j]) for j in range(N_INPUTS)]
        w = [b.fmul(v, v) for v in x] + x  # [x*x, x, 1]: the last term's weight is 1

        def gaussian(b: Any, g: Any) -> None:  # a[g] = exp(M[g] . w), M's rows down MT
            q = b.fmul(at(b, MT, g), w[0])
            for t in range(1, N_TERMS):
                m = at(b, MT, b.add(b.mul(ir.Constant(i64, t), k), g))
                q = b.fadd(q, m if t == N_TERMS - 1 else b.fmul(m, w[t]))
            b.store(emit_exp(mod, b, q), b.gep(a, [g]))

        loop(b, zero, k, gaussian, "gauss")
        row_o = b.mul(r, c)
        first = b.icmp_signed("==", r, zero)
        prev_row = b.gep(out, [b.sub(row_o, c)])

        def filtered(b: Any, o: Any, raw: Any) -> None:  # eq. 8, as the eq8 kernel has it
            prev_p = b.select(first, b.gep(co0, [o]), b.gep(prev_row, [o]))
            filt = b.fadd(b.fmul(yf, b.fadd(raw, at(b, bias, o))), b.fmul(fx, b.load(prev_p)))
            b.store(filt, b.gep(out, [b.add(row_o, o)]))

        def output(b: Any, o: Any) -> None:
            # a dot product over the Gaussians, summed in any order (``reassoc``): vectorised
            b.store(d0, acc)
            row_g = b.mul(o, k)

            def add(b: Any, g: Any) -> None:
                prod = b.fmul(at(b, Gt, b.add(row_g, g)), at(b, a, g))
                b.store(b.fadd(b.load(acc), prod, flags=["reassoc"]), acc)

            loop(b, zero, k, add, "dot")
            filtered(b, o, b.load(acc))

        loop(b, zero, c, output, "out")

    loop(b, zero, n, row, "row")
    b.ret_void()
