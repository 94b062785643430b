"""candump lines of one layout parsed by a compiled loop (LLVM IR, built into ``llvmkernels``'
module): ``diagd.can.candump_blocks``' fixed-layout route, without its numpy passes.

The numpy reference is ``candump_blocks._parse_fixed``: the same rows accepted, the same
fields, tested equal on random and damaged lines (tests/can/test_logs.py runs both routes). It
lives with the other compiled kernels (one object file, one cache, one fallback); the numpy
route stays wherever the kernels are missing, off or not worth loading.
"""

from __future__ import annotations

from typing import Any

from diagd.diagnosis.llvmmath import at, loop

TS_LIMIT = 2**53  # scaled timestamps at or above it are left to the per-line parser


def add_candump_function(mod: Any) -> None:
    """Add ``candump_fixed`` to the module ``mod``:

    void candump_fixed(i8* buf, i64* starts, i64 k, i8* tmpl, i64* fixed, i64 nf, i64* tsc,
                       i64 nt, i64 i0, i64 i1, i64 d0, i64 d1, i64 rt, i16* hexval, i64 id_max,
                       i8* ok, i64* scaled, i64* ids, i8* data, i8* rx)

    Row r is the line at ``buf + starts[r]``, laid out as the template line ``tmpl``: the
    columns ``fixed`` (nf of them) must equal it, ``tsc`` (nt) hold the timestamp's digits,
    ``i0:i1`` the ID's and ``d0:d1`` the data's hex digits, ``rt`` the R/T suffix (-1: none);
    ``hexval`` is the value of each byte as a hex digit (-1: none). Writes per row: ``ok``
    (1: the row follows the layout), ``scaled`` (the timestamp's digits as one integer), ``ids``,
    ``data`` (8 bytes a row; bytes past the layout's length are left as they are) and ``rx``
    (0 for a ``T``/``t`` suffix). Column by column of one kind at a time: loops of the same
    length on every row, which the branch predictor learns (one switch a byte did not).
    """
    from llvmlite import ir

    i1t, i8, i16, i64 = ir.IntType(1), ir.IntType(8), ir.IntType(16), ir.IntType(64)
    p8, p16, p64 = i8.as_pointer(), i16.as_pointer(), i64.as_pointer()
    args = [p8, p64, i64, p8, p64, i64, p64, i64, i64, i64, i64, i64, i64, p16, i64,
            p8, p64, p64, p8, p8]  # fmt: skip
    f = ir.Function(mod, ir.FunctionType(ir.VoidType(), args), "candump_fixed")
    (buf, starts, k, tmpl, fixed, nf, tsc, nt, i0, i1, d0, d1, rt, hexval, id_max,
     ok, scaled, ids, data, rx) = f.args  # fmt: skip
    b = ir.IRBuilder(f.append_basic_block("entry"))

    def c64(v: int) -> Any:
        return ir.Constant(i64, v)

    # the row's running values: stack slots in the entry block (registers after mem2reg)
    ok_s, acc_s = b.alloca(i1t), b.alloca(i64)
    has_rt = b.icmp_signed(">=", rt, c64(0))
    rt_col = b.select(has_rt, rt, c64(0))

    def row(b: Any, r: Any) -> None:
        s = at(b, starts, r)

        def byte(b: Any, col: Any) -> Any:
            return at(b, buf, b.add(s, col))

        def ok_and(b: Any, cond: Any) -> None:
            b.store(b.and_(b.load(ok_s), cond), ok_s)

        def hex_at(b: Any, col: Any) -> Any:
            h = b.sext(at(b, hexval, b.zext(byte(b, col), i64)), i64)
            ok_and(b, b.icmp_signed(">=", h, c64(0)))
            return h

        b.store(ir.Constant(i1t, 1), ok_s)
        loop(b, c64(0), nf, lambda b, j: ok_and(
            b, b.icmp_unsigned("==", byte(b, at(b, fixed, j)), at(b, tmpl, at(b, fixed, j)))
        ), "fixed")  # fmt: skip
        b.store(c64(0), acc_s)

        def digit(b: Any, j: Any) -> None:
            d = b.sub(b.zext(byte(b, at(b, tsc, j)), i64), c64(0x30))  # below '0': large
            ok_and(b, b.icmp_unsigned("<=", d, c64(9)))
            b.store(b.add(b.mul(b.load(acc_s), c64(10)), d), acc_s)

        loop(b, c64(0), nt, digit, "ts")
        ok_and(b, b.icmp_signed("<", b.load(acc_s), c64(TS_LIMIT)))
        b.store(b.load(acc_s), b.gep(scaled, [r]))
        b.store(c64(0), acc_s)
        loop(b, i0, i1, lambda b, col: b.store(
            b.add(b.mul(b.load(acc_s), c64(16)), hex_at(b, col)), acc_s), "id")  # fmt: skip
        b.store(b.load(acc_s), b.gep(ids, [r]))
        ok_and(b, b.icmp_unsigned("<=", b.zext(byte(b, i0), i64), id_max))
        n_bytes = b.lshr(b.sub(d1, d0), c64(1))

        def data_byte(b: Any, j: Any) -> None:
            col = b.add(d0, b.mul(j, c64(2)))
            v = b.add(b.mul(hex_at(b, col), c64(16)), hex_at(b, b.add(col, c64(1))))
            b.store(b.trunc(v, i8), b.gep(data, [b.add(b.mul(r, c64(8)), j)]))

        loop(b, c64(0), n_bytes, data_byte, "data")
        low = b.or_(byte(b, rt_col), ir.Constant(i8, 0x20))
        is_r = b.icmp_unsigned("==", low, ir.Constant(i8, 0x72))
        is_t = b.icmp_unsigned("==", low, ir.Constant(i8, 0x74))
        ok_and(b, b.or_(b.not_(has_rt), b.or_(is_r, is_t)))
        b.store(b.zext(b.or_(b.not_(has_rt), is_r), i8), b.gep(rx, [r]))
        b.store(b.zext(b.load(ok_s), i8), b.gep(ok, [r]))

    loop(b, c64(0), k, row, "row")
    b.ret_void()
