"""The trace's CSV text as a compiled loop (LLVM IR, built into ``llvmkernels``' module).

``diagd.runtime.trace.table_text`` (numpy) is the reference: the same rows, byte for byte, with
the same rules. Integers (``d``), ``.Nf`` and ``.6g`` floats and strings (``s``, by a code into a
table) are written digit by digit; a float is rounded as Python's ``format()`` rounds it (on its
exact binary value, half to even) by the reference's arithmetic: one correctly rounded scaling
by a power of ten, then ``rint``. Where that cannot decide (a scaled fraction within 2**-26 of
one half, or a value outside the range the scaling is exact in) the kernel writes nothing and
notes the place: :func:`table_bytes` puts Python's own ``format()`` of the value there. One pass
over the rows instead of about 30 numpy passes a column: 16,384 trace rows in 5.5 ms against
26.5 ms (measured 2026-12-25 on this project's 2-core machine).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

KIND_INT, KIND_G6, KIND_STR, KIND_FIXED = 0, 1, 2, 3
TIE_MARGIN = 2.0**-26  # as the reference's _TIE_MARGIN
SLOW_CAP = 4096  # places noted for Python per call; more: the call is made again with room


def add_text_function(mod: Any) -> None:
    """Add ``table_text`` to the module ``mod``:

    i64 table_text(i64 n, i64 ncol, i64* kinds, i64* decs, i64* cols, i8* strs, i64* offs,
                   i8* out, i64* slow, i64 slow_cap, i64* n_slow)

    ``cols[j]``: the address of column j's n values (int64 for ``d`` and strings' codes, float64
    else); ``strs[offs[c]:offs[c + 1]]``: string c's bytes. Writes the rows' text to ``out``
    and returns its length; each value left to Python is noted as (its place in ``out``, row,
    column) in ``slow`` while there is room (``n_slow``: how many there are).
    """
    from llvmlite import ir

    i1, i8, i16, i64 = ir.IntType(1), ir.IntType(8), ir.IntType(16), ir.IntType(64)
    dbl = ir.DoubleType()
    p8, p64 = i8.as_pointer(), i64.as_pointer()
    pdbl = dbl.as_pointer()

    def c64(v: int) -> Any:
        return ir.Constant(i64, v)

    def cd(v: float) -> Any:
        return ir.Constant(dbl, v)

    def ch(s: str) -> Any:
        return ir.Constant(i8, ord(s))

    def constant_table(name: str, typ: Any, values: list) -> Any:
        t = ir.ArrayType(typ, len(values))
        g = ir.GlobalVariable(mod, t, name)
        g.global_constant = True
        g.linkage = "internal"
        g.initializer = ir.Constant(t, values)
        return g

    floor = mod.declare_intrinsic("llvm.floor", [dbl])
    rint = mod.declare_intrinsic("llvm.rint", [dbl])
    fabs = mod.declare_intrinsic("llvm.fabs", [dbl])
    ctlz = ir.Function(mod, ir.FunctionType(i64, [i64, i1]), "llvm.ctlz.i64")  # (x, poison at 0)
    pow10_t = ir.ArrayType(dbl, 23)
    pow10 = ir.GlobalVariable(mod, pow10_t, "diagd_text_pow10")
    pow10.global_constant = True
    pow10.linkage = "internal"
    pow10.initializer = ir.Constant(pow10_t, [float(10**k) for k in range(23)])
    pow10u = constant_table("diagd_text_pow10u", i64, [10**k for k in range(20)])
    pairs = constant_table(  # "00", "01", ... "99" as little-endian 16-bit words
        "diagd_text_pairs", i16, [ord(f"{k:02d}"[0]) | ord(f"{k:02d}"[1]) << 8 for k in range(100)]
    )

    def function(name: str, ret: Any, args: list[Any], linkage: str = "internal"):
        """The function, a builder for its body and one for its allocas (in its entry
        block, so that a variable is one stack slot however often a loop sets it)."""
        f = ir.Function(mod, ir.FunctionType(ret, args), name)
        if linkage:
            f.linkage = linkage
        entry, body = f.append_basic_block("entry"), f.append_basic_block("body")
        top = ir.IRBuilder(entry)
        top.position_before(top.branch(body))
        return f, ir.IRBuilder(body), top

    def while_(b: ir.IRBuilder, cond, body, name: str) -> None:
        """while cond(b): body(b) (the state in allocas)."""
        head = b.append_basic_block(name + ".cond")
        inner = b.append_basic_block(name + ".body")
        done = b.append_basic_block(name + ".end")
        b.branch(head)
        b.position_at_end(head)
        b.cbranch(cond(b), inner, done)
        b.position_at_end(inner)
        body(b)
        b.branch(head)
        b.position_at_end(done)

    def put(b: ir.IRBuilder, out, pos_slot, byte) -> None:
        pos = b.load(pos_slot)
        b.store(byte, b.gep(out, [pos]))
        b.store(b.add(pos, c64(1)), pos_slot)

    def var(b: ir.IRBuilder, typ, init, top: ir.IRBuilder) -> Any:
        """A variable (a stack slot made by ``top``), set to ``init`` where ``b`` is."""
        slot = top.alloca(typ)
        b.store(init, slot)
        return slot

    # i64 put_digits(i8* out, i64 pos, i64 v, i64 count): exactly `count` digits of v (v >= 0,
    # unsigned), zero-padded; the position after them
    put_digits, b, top = function("diagd_put_digits", i64, [p8, i64, i64, i64])
    out, pos, v, count = put_digits.args
    vs = var(b, i64, v, top)
    ks = var(b, i64, count, top)

    def pair(b):  # two digits a step, from the table of 00..99
        k = b.sub(b.load(ks), c64(2))
        b.store(k, ks)
        x = b.load(vs)
        q = b.udiv(x, c64(100))
        two = b.load(b.gep(pairs, [c64(0), b.sub(x, b.mul(q, c64(100)))]))
        b.store(two, b.bitcast(b.gep(out, [b.add(pos, k)]), i16.as_pointer()), align=1)
        b.store(q, vs)

    while_(b, lambda b: b.icmp_signed(">", b.load(ks), c64(1)), pair, "pair")
    with b.if_then(b.icmp_signed("==", b.load(ks), c64(1))):
        d = b.trunc(b.urem(b.load(vs), c64(10)), i8)
        b.store(b.add(d, ch("0")), b.gep(out, [pos]))
    b.ret(b.add(pos, count))

    # i64 put_uint(i8* out, i64 pos, i64 v): v (unsigned) without leading zeros
    put_uint, b, top = function("diagd_put_uint", i64, [p8, i64, i64])
    out, pos, v = put_uint.args
    ns = var(b, i64, c64(1), top)  # digits: 1 + the powers of ten 10 .. 10**19 that v reaches
    while_(
        b,
        lambda b: b.and_(
            b.icmp_signed("<", b.load(ns), c64(20)),
            b.icmp_unsigned(">=", v, b.load(b.gep(pow10u, [c64(0), b.load(ns)]))),
        ),
        lambda b: b.store(b.add(b.load(ns), c64(1)), ns),
        "cnt",
    )
    b.ret(b.call(put_digits, [out, pos, v, b.load(ns)]))

    # i64 put_word(i8* out, i64 pos, double x): nan, inf, -inf (x not finite); -0 or 0 (x zero)
    put_word, b, top = function("diagd_put_word", i64, [p8, i64, dbl])
    out, pos, x = put_word.args
    ps = var(b, i64, pos, top)
    neg = b.icmp_signed("<", b.bitcast(x, i64), c64(0))
    with b.if_else(b.fcmp_unordered("uno", x, x)) as (is_nan, other):
        with is_nan:
            for c in "nan":
                put(b, out, ps, ch(c))
        with other:
            with b.if_then(neg):
                put(b, out, ps, ch("-"))
            with b.if_else(b.fcmp_ordered("==", x, cd(0.0))) as (is_zero, is_inf):
                with is_zero:
                    put(b, out, ps, ch("0"))
                with is_inf:
                    for c in "inf":
                        put(b, out, ps, ch(c))
    b.ret(b.load(ps))

    def pair_at(b, k):
        """The two digits of k (0 .. 99) as a 16-bit word, zero-extended."""
        return b.zext(b.load(b.gep(pairs, [c64(0), k])), i64)

    def word(b, buf, at, v):
        """The 8 bytes of v (little-endian) at buf[at:at + 8]."""
        b.store(v, b.bitcast(b.gep(buf, [at]), p64), align=1)

    def pow10_at(b, k):
        return b.load(b.gep(pow10, [c64(0), k]))

    def near_tie(b, p):
        """|p - floor(p) - 0.5| <= TIE_MARGIN: the rounding cannot be decided here."""
        frac = b.fsub(b.fsub(p, b.call(floor, [p])), cd(0.5))
        return b.fcmp_unordered("ule", b.call(fabs, [frac]), cd(TIE_MARGIN))

    # i64 put_fixed(i8* out, i64 pos, double x, i64 dec): format(x, f".{dec}f"), or -1 (Python)
    put_fixed, b, top = function("diagd_put_fixed", i64, [p8, i64, dbl, i64])
    out, pos, x, dec = put_fixed.args
    finite = b.fcmp_ordered("<", b.call(fabs, [x]), cd(math.inf))
    with b.if_then(b.not_(finite)):
        b.ret(b.call(put_word, [out, pos, x]))
    a = b.call(fabs, [x])
    with b.if_then(b.not_(b.fcmp_ordered("<", a, cd(2.0**52)))):
        b.ret(c64(-1))
    scale = pow10_at(b, dec)
    ip = b.call(floor, [a])
    p = b.fmul(b.fsub(a, ip), scale)  # a - ip is exact; one rounding
    with b.if_then(near_tie(b, p)):
        b.ret(c64(-1))
    fp = b.call(rint, [p])
    carry = b.fcmp_ordered(">=", fp, scale)
    ip = b.select(carry, b.fadd(ip, cd(1.0)), ip)
    fp = b.select(carry, cd(0.0), fp)
    ps = var(b, i64, pos, top)
    with b.if_then(b.icmp_signed("<", b.bitcast(x, i64), c64(0))):
        put(b, out, ps, ch("-"))
    b.store(b.call(put_uint, [out, b.load(ps), b.fptosi(ip, i64)]), ps)
    with b.if_then(b.icmp_signed(">", dec, c64(0))):
        put(b, out, ps, ch("."))
        b.store(b.call(put_digits, [out, b.load(ps), b.fptosi(fp, i64), dec]), ps)
    b.ret(b.load(ps))

    # i64 put_g6(i8* out, i64 pos, double x): format(x, ".6g"), or -1 (Python)
    put_g6, b, top = function("diagd_put_g6", i64, [p8, i64, dbl])
    out, pos, x = put_g6.args
    a = b.call(fabs, [x])
    special = b.or_(b.not_(b.fcmp_ordered("<", a, cd(math.inf))), b.fcmp_ordered("==", a, cd(0.0)))
    with b.if_then(special):
        b.ret(b.call(put_word, [out, pos, x]))
    with b.if_then(
        b.not_(b.and_(b.fcmp_ordered(">=", a, cd(1e-15)), b.fcmp_ordered("<", a, cd(1e25))))
    ):
        b.ret(c64(-1))
    # the decimal exponent from the binary one (floor(log10 a) or one less; corrected below)
    e2 = b.sub(b.and_(b.lshr(b.bitcast(a, i64), c64(52)), c64(0x7FF)), c64(1023))
    est = b.call(floor, [b.fmul(b.sitofp(e2, dbl), cd(0.30102999566398120))])
    es = var(b, i64, b.fptosi(est, i64), top)
    ds = var(b, dbl, cd(0.0), top)
    tries = var(b, i64, c64(0), top)
    ok = var(b, i1, ir.Constant(i1, 0), top)

    def scaled(b):
        k = b.sub(c64(5), b.load(es))
        up = b.icmp_signed(">=", k, c64(0))
        kk = b.select(up, k, b.neg(k))
        kk = b.select(b.icmp_signed(">", kk, c64(22)), c64(22), kk)
        s = pow10_at(b, kk)
        p = b.select(up, b.fmul(a, s), b.fdiv(a, s))
        d = b.call(rint, [p])
        b.store(d, ds)
        hi = b.fcmp_ordered(">=", d, cd(1e6))
        lo = b.fcmp_ordered("<", d, cd(1e5))
        fine = b.not_(b.or_(hi, lo))
        with b.if_then(near_tie(b, p)):  # each rounding decides (the digits, or the exponent)
            b.ret(c64(-1))
        b.store(fine, ok)
        step = b.sub(b.zext(hi, i64), b.zext(lo, i64))
        b.store(b.add(b.load(es), step), es)
        b.store(b.add(b.load(tries), c64(1)), tries)

    while_(
        b,
        lambda b: b.and_(b.not_(b.load(ok)), b.icmp_signed("<", b.load(tries), c64(3))),
        scaled,
        "exp",
    )
    with b.if_then(b.not_(b.load(ok))):
        b.ret(c64(-1))
    e = b.load(es)
    di = b.fptosi(b.load(ds), i64)  # 100000 .. 999999
    # its six digits in one word, the first in the lowest byte (two from the table at a time)
    hi2 = b.udiv(di, c64(10000))
    rest = b.sub(di, b.mul(hi2, c64(10000)))
    mid2 = b.udiv(rest, c64(100))
    w = b.or_(
        b.or_(pair_at(b, hi2), b.shl(pair_at(b, mid2), c64(16))),
        b.shl(pair_at(b, b.sub(rest, b.mul(mid2, c64(100)))), c64(32)),
    )
    # the last non-zero digit: the first is one, so ctlz counts at most 5 zero digits' bytes
    zeros = b.xor(w, c64(0x303030303030))
    last = b.sub(c64(5), b.lshr(b.call(ctlz, [b.shl(zeros, c64(16)), ir.Constant(i1, 0)]), c64(3)))
    # Each form is written as whole words (the buffer has room past the text: what lies past
    # the value's length is overwritten by what follows), its length counted.
    neg = b.zext(b.icmp_signed("<", b.bitcast(x, i64), c64(0)), i64)
    b.store(ch("-"), b.gep(out, [pos]))
    at = b.add(pos, neg)
    sci = b.or_(b.icmp_signed("<", e, c64(-4)), b.icmp_signed(">=", e, c64(6)))
    has_frac = b.zext(b.icmp_signed(">", last, c64(0)), i64)
    with b.if_then(sci):  # d[.ddddd]e+XX
        lo8 = b.and_(w, c64(0xFF))
        word(b, out, at, b.or_(b.or_(lo8, c64(ord(".") << 8)), b.shl(b.lshr(w, c64(8)), c64(16))))
        mant = b.add(c64(1), b.mul(has_frac, b.add(last, c64(1))))
        neg_e = b.icmp_signed("<", e, c64(0))
        tail = b.or_(
            b.or_(c64(ord("e")), b.shl(b.zext(b.select(neg_e, ch("-"), ch("+")), i64), c64(8))),
            b.shl(pair_at(b, b.select(neg_e, b.neg(e), e)), c64(16)),
        )
        word(b, out, b.add(at, mant), tail)
        b.ret(b.add(b.add(at, mant), c64(4)))
    with b.if_then(b.icmp_signed("<", e, c64(0))):  # 0.[000]ddd
        word(b, out, at, c64(int.from_bytes(b"0.000000", "little")))
        lead = b.sub(c64(1), e)  # "0." and -e - 1 zeros
        word(b, out, b.add(at, lead), w)
        b.ret(b.add(at, b.add(lead, b.add(last, c64(1)))))
    # ddd[.ddd]: the digits, then the point and the digits from e + 1 on
    word(b, out, at, w)
    ints = b.add(e, c64(1))
    word(
        b, out, b.add(at, ints), b.or_(c64(ord(".")), b.shl(b.lshr(w, b.mul(ints, c64(8))), c64(8)))
    )
    frac = b.zext(b.icmp_signed(">", last, e), i64)
    b.ret(b.add(at, b.add(ints, b.mul(frac, b.add(b.sub(last, e), c64(1))))))

    # the rows
    fn_t = ir.FunctionType(i64, [i64, i64, p64, p64, p64, p8, p64, p8, p64, i64, p64])
    f, b, top = function("table_text", fn_t.return_type, list(fn_t.args), linkage="")
    n, ncol, kinds, decs, cols, strs, offs, out, slow, slow_cap, n_slow = f.args
    ps = var(b, i64, c64(0), top)
    nsl = var(b, i64, c64(0), top)
    r = var(b, i64, c64(0), top)
    j = var(b, i64, c64(0), top)

    def value(b):
        jj = b.load(j)
        rr = b.load(r)
        with b.if_then(b.icmp_signed(">", jj, c64(0))):
            put(b, out, ps, ch(","))
        kind = b.load(b.gep(kinds, [jj]))
        base = b.load(b.gep(cols, [jj]))
        pos = b.load(ps)
        got = var(b, i64, pos, top)
        sw_end = b.append_basic_block("kind.end")
        blocks = {k: b.append_basic_block(f"kind.{k}") for k in (KIND_INT, KIND_G6, KIND_STR)}
        default = b.append_basic_block("kind.fixed")
        sw = b.switch(kind, default)
        for k, blk in blocks.items():
            sw.add_case(c64(k), blk)
        b.position_at_end(blocks[KIND_INT])
        iv = b.load(b.gep(b.inttoptr(base, p64), [rr]))
        neg = b.icmp_signed("<", iv, c64(0))
        with b.if_then(neg):
            b.store(ch("-"), b.gep(out, [pos]))
        at = b.add(pos, b.zext(neg, i64))
        b.store(b.call(put_uint, [out, at, b.select(neg, b.neg(iv), iv)]), got)
        b.branch(sw_end)
        b.position_at_end(blocks[KIND_G6])
        xv = b.load(b.gep(b.inttoptr(base, pdbl), [rr]))
        b.store(b.call(put_g6, [out, pos, xv]), got)
        b.branch(sw_end)
        b.position_at_end(blocks[KIND_STR])
        code = b.load(b.gep(b.inttoptr(base, p64), [rr]))
        lo = b.load(b.gep(offs, [code]))
        hi = b.load(b.gep(offs, [b.add(code, c64(1))]))
        k = var(b, i64, lo, top)

        def copy(b):
            kk = b.load(k)
            b.store(b.load(b.gep(strs, [kk])), b.gep(out, [b.add(pos, b.sub(kk, lo))]))
            b.store(b.add(kk, c64(1)), k)

        while_(b, lambda b: b.icmp_signed("<", b.load(k), hi), copy, "s")
        b.store(b.add(pos, b.sub(hi, lo)), got)
        b.branch(sw_end)
        b.position_at_end(default)
        xv = b.load(b.gep(b.inttoptr(base, pdbl), [rr]))
        b.store(b.call(put_fixed, [out, pos, xv, b.load(b.gep(decs, [jj]))]), got)
        b.branch(sw_end)
        b.position_at_end(sw_end)
        g = b.load(got)
        with b.if_else(b.icmp_signed("<", g, c64(0))) as (left, done):
            with left:  # for Python: noted, nothing written
                cnt = b.load(nsl)
                with b.if_then(b.icmp_signed("<", cnt, slow_cap)):
                    at3 = b.mul(cnt, c64(3))
                    b.store(pos, b.gep(slow, [at3]))
                    b.store(rr, b.gep(slow, [b.add(at3, c64(1))]))
                    b.store(jj, b.gep(slow, [b.add(at3, c64(2))]))
                b.store(b.add(cnt, c64(1)), nsl)
            with done:
                b.store(g, ps)
        b.store(b.add(jj, c64(1)), j)

    def row(b):
        b.store(c64(0), j)
        while_(b, lambda b: b.icmp_signed("<", b.load(j), ncol), value, "col")
        put(b, out, ps, ch("\n"))
        b.store(b.add(b.load(r), c64(1)), r)

    while_(b, lambda b: b.icmp_signed("<", b.load(r), n), row, "row")
    b.store(b.load(nsl), n_slow)
    b.ret(b.load(ps))


# -- the caller's side ------------------------------------------------------------------------------
def _spec_kind(spec: str) -> tuple[int, int, int]:
    """(kind, decimals, the widest text of a value) of a spec."""
    if spec == "d":
        return KIND_INT, 0, 20
    if spec == ".6g":
        return KIND_G6, 0, 12
    if spec == "s":
        return KIND_STR, 0, 0
    if spec.startswith(".") and spec.endswith("f") and spec[1:-1].isdigit():
        dec = int(spec[1:-1])
        if dec <= 22:
            return KIND_FIXED, dec, 1 + 16 + 1 + dec  # |x| < 2**52: 16 digits
    raise ValueError(f"table_text: spec {spec!r} not one of d, .6g, .Nf (N <= 22), s")


def table_bytes(fn: Any, columns: list[tuple[Any, str]]) -> bytes:
    """``diagd.runtime.trace.table_text(columns)`` as ASCII bytes, by the compiled
    ``table_text`` ``fn`` (a ctypes function)."""
    n = len(columns[0][0])
    ncol = len(columns)
    kinds = np.empty(ncol, np.int64)
    decs = np.zeros(ncol, np.int64)
    keep: list[np.ndarray] = []  # the arrays the addresses point into, alive through the call
    floats: list[np.ndarray | None] = []
    table, offs = [b""], [0]  # strings' bytes and offsets (offs of code c: offs[c], offs[c+1])
    width = ncol
    for j, (values, spec) in enumerate(columns):
        if len(values) != n:
            raise ValueError("table_text: columns of unequal length")
        kind, dec, wide = _spec_kind(spec)
        kinds[j], decs[j] = kind, dec
        if kind == KIND_STR:
            objs = np.asarray(values, dtype=object).tolist()
            codes = {s: k for k, s in enumerate(dict.fromkeys(objs))}  # in order of appearance
            seq = np.fromiter(map(codes.__getitem__, objs), np.int64, n)
            first = len(offs) - 1
            for s in codes:
                word = str(s).encode("ascii")
                table.append(word)
                offs.append(offs[-1] + len(word))
                wide = max(wide, len(word))
            arr = seq + first
            floats.append(None)
        elif kind == KIND_INT:
            arr = np.ascontiguousarray(values, dtype=np.int64)
            floats.append(None)
        else:
            arr = np.ascontiguousarray(values, dtype=np.float64)
            floats.append(arr)
        keep.append(arr)
        width += wide
    cols = np.array([a.ctypes.data for a in keep], dtype=np.int64)
    strs = np.frombuffer(b"".join(table) + b"\0", np.uint8)
    off_arr = np.array(offs, dtype=np.int64)
    out = np.empty(n * width + 16, np.uint8)  # room for a value's last word past the text
    cap = SLOW_CAP
    while True:
        slow = np.empty(3 * cap, np.int64)
        n_slow = np.zeros(1, np.int64)
        size = fn(n, ncol, kinds.ctypes.data, decs.ctypes.data, cols.ctypes.data,
                  strs.ctypes.data, off_arr.ctypes.data, out.ctypes.data, slow.ctypes.data,
                  cap, n_slow.ctypes.data)  # fmt: skip
        if int(n_slow[0]) <= cap:
            break
        cap = int(n_slow[0])
    del keep
    body = out.data[:size]
    if not n_slow[0]:
        return bytes(body)
    parts: list[Any] = []
    prev = 0
    for place, row, col in slow[: 3 * int(n_slow[0])].reshape(-1, 3).tolist():
        x = floats[col]
        assert x is not None  # only floats are left to Python
        parts.append(body[prev:place])
        parts.append(format(float(x[row]), columns[col][1]).encode("ascii"))
        prev = place
    parts.append(body[prev:])
    return b"".join(parts)
