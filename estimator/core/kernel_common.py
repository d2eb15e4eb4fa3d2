"""Kernel code shared by the ESKF, MEKF and InEKF: packed-buffer views, the status-record view,
the IMU ring buffer and the measurement queue. Numba, dtype-generic, allocation-free.

Packed buffers (layout.PackPlan): ``ib[HDR_STRIDE·slot : +3]`` = (offset, length, columns) of the
array in slot ``slot`` (floats in ``fb``, ints in ``ib``). The views are plain slices; a matrix view
is a slice reshaped to (length / columns, columns); the ``*_nonrt`` variants build the same views
directly (an intrinsic, ~6 ns a view) for functions compiled without NRT only.
The view helpers are inlined at the numba IR level: the packed entry points are compiled without
NRT, and a non-NRT function may not return an array it did not receive.

Cache trap: numba's on-disk cache is keyed on each caller's own source file, and the helpers here
are inlined into (and their constants frozen in) the callers' cached code. After editing this file,
like params.py / layout.py / status.py, run ``make clean-cache``.

Boxing trap: numba keys a function's compilations by signature, not by NRT flag, so a helper that a
non-NRT entry point calls (e.g. ``eskf.kernels.unpack``) may be reused as is when Python calls it,
and the views it returns then carry no meminfo. Read kernel views back inside compiled code only.
"""

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic, overload

from estimator.core.layout import BLK_BA, BLK_BAROB, BLK_BG, BLK_GNSSB, BLK_MAGB, HDR_STRIDE
from estimator.core.params import (
    IV_COUNT,
    IV_HEAD,
    IV_IMU_OVF,
    IV_INIT,
    PRM_ACCEL_BIAS_RW,
    PRM_ACCEL_LIMIT,
    PRM_BARO_BIAS_RW,
    PRM_GNSS_BIAS_SIGMA,
    PRM_GNSS_BIAS_SIGMA_D,
    PRM_GYRO_BIAS_RW,
    PRM_GYRO_LIMIT,
    PRM_MAG_BIAS_RW,
)
from estimator.core.status import status_dtype


@intrinsic
def raw_view(typingctx, buf, off, rows, cols):
    """A C-contiguous (rows, cols) view of the 1-D array ``buf`` from element ``off``, sharing its
    memory (and meminfo). No checks: only for offsets from a PackPlan header, which are in bounds
    by construction. ~6 ns, against ~33 ns for ``buf[o:o + r·c].reshape((r, c))``. The view has no
    parent object: returned to Python it is boxed as a new array on the meminfo (with the parent
    set, numba's boxing would hand back the whole parent buffer)."""
    ret = types.Array(buf.dtype, 2, "C")
    sig = ret(buf, off, rows, cols)

    def codegen(context, builder, sig, args):
        bv, ov, rv, cv = args
        src = context.make_array(sig.args[0])(context, builder, bv)
        out = context.make_array(ret)(context, builder)
        itemsize = context.get_constant(types.intp, context.get_abi_sizeof(context.get_data_type(buf.dtype)))
        data = builder.gep(src.data, [ov], inbounds=True)
        shape = cgutils.pack_array(builder, [rv, cv])
        strides = cgutils.pack_array(builder, [builder.mul(cv, itemsize), itemsize])
        context.populate_array(out, data=data, shape=shape, strides=strides, itemsize=itemsize,
                               meminfo=src.meminfo, parent=cgutils.get_null_value(src.parent.type))
        return impl_ret_borrowed(context, builder, ret, out._getvalue())
    return sig, codegen


@intrinsic
def raw_vec(typingctx, buf, off, length):
    """A 1-D view of ``buf[off:off + length]`` without slice normalisation (see ``raw_view``)."""
    ret = types.Array(buf.dtype, 1, "C")
    sig = ret(buf, off, length)

    def codegen(context, builder, sig, args):
        bv, ov, lv = args
        src = context.make_array(sig.args[0])(context, builder, bv)
        out = context.make_array(ret)(context, builder)
        itemsize = context.get_constant(types.intp, context.get_abi_sizeof(context.get_data_type(buf.dtype)))
        data = builder.gep(src.data, [ov], inbounds=True)
        context.populate_array(out, data=data, shape=cgutils.pack_array(builder, [lv]),
                               strides=cgutils.pack_array(builder, [itemsize]), itemsize=itemsize,
                               meminfo=src.meminfo, parent=cgutils.get_null_value(src.parent.type))
        return impl_ret_borrowed(context, builder, ret, out._getvalue())
    return sig, codegen


@njit(cache=True, inline="always")
def view2(buf, off, rows, cols):
    """(rows, cols) view of the 1-D array ``buf`` from element ``off`` (slice + reshape)."""
    return buf[off:off + rows * cols].reshape((rows, cols))


@njit(cache=True, inline="always")
def fvec(fb, ib, slot):
    """1-D view of float array ``slot``."""
    s = HDR_STRIDE * slot
    o = ib[s]
    return fb[o:o + ib[s + 1]]


@njit(cache=True, inline="always")
def fmat(fb, ib, slot):
    """2-D (rows × columns) view of float array ``slot``."""
    s = HDR_STRIDE * slot
    c = ib[s + 2]
    return view2(fb, ib[s], ib[s + 1] // c, c)


@njit(cache=True, inline="always")
def ivec(ib, slot):
    """1-D view of int64 array ``slot`` (stored in ``ib`` after the header)."""
    s = HDR_STRIDE * slot
    o = ib[s]
    return ib[o:o + ib[s + 1]]


# The same views built by the intrinsics above (~6 ns instead of ~7–33 ns). ONLY for functions
# compiled with ``_nrt=False`` (no reference counting): in NRT-compiled code a function returning
# these views corrupts the heap (measured: "malloc(): unaligned tcache chunk" when a tuple of them
# is returned), so the NRT-safe helpers above are the default.
@njit(cache=True, inline="always")
def fvec_nonrt(fb, ib, slot):
    s = HDR_STRIDE * slot
    return raw_vec(fb, ib[s], ib[s + 1])


@njit(cache=True, inline="always")
def fmat_nonrt(fb, ib, slot):
    s = HDR_STRIDE * slot
    c = ib[s + 2]
    return raw_view(fb, ib[s], ib[s + 1] // c, c)


@njit(cache=True, inline="always")
def ivec_nonrt(ib, slot):
    s = HDR_STRIDE * slot
    return raw_vec(ib, ib[s], ib[s + 1])


ST32 = status_dtype(np.float32)
ST64 = status_dtype(np.float64)


def status_view(raw, like):
    """The fusion-status records stored in the int64 words ``raw``, typed for ``like``'s dtype."""
    return raw.view(status_dtype(like.dtype))


@overload(status_view, jit_options={"_nrt": True})
def _status_view_ov(raw, like):
    if like.dtype == types.float32:
        return lambda raw, like: raw.view(ST32)
    return lambda raw, like: raw.view(ST64)


def status_words(n_records: int, float_dtype) -> int:
    """int64 words that hold ``n_records`` status records of the given float dtype."""
    sd = status_dtype(float_dtype)
    assert sd.itemsize % 8 == 0
    return n_records * (sd.itemsize // 8)


# The helpers below are inlined at the numba IR level (``inline="always"``): numba links a cached
# module's functions as object code, so LLVM cannot inline across files, and a call per sample
# measurably slowed the MEKF (batched 0.29 → 0.51 µs) and the InEKF (per call 1.35 → 2.2 µs).
# --------------------------------------------------------------------------------------------
# IMU sample checks and the IMU ring buffer (ESKF, InEKF: samples wait for the delayed horizon)
# --------------------------------------------------------------------------------------------
# The ring's state lives in the filter's int vector: iv[IV_HEAD] is the next write, iv[IV_COUNT]
# the samples held (oldest = the tail). Sample times are in ``imu_t``; the data rows are the
# filter's own (each writes its columns at the returned slot).
@njit(cache=True, inline="always")
def imu_sample_ok(prm, g0, g1, g2, a0, a1, a2):
    """True if the sample is finite and inside the gyro/accelerometer limits of ``prm``."""
    gl = prm[PRM_GYRO_LIMIT]
    al = prm[PRM_ACCEL_LIMIT]
    return (np.isfinite(g0) and np.isfinite(g1) and np.isfinite(g2)
            and np.isfinite(a0) and np.isfinite(a1) and np.isfinite(a2)
            and abs(g0) <= gl and abs(g1) <= gl and abs(g2) <= gl
            and abs(a0) <= al and abs(a1) <= al and abs(a2) <= al)


@njit(cache=True, inline="always")
def ring_tail(iv, n_slots):
    """Slot of the oldest buffered sample."""
    return (iv[IV_HEAD] - iv[IV_COUNT]) % n_slots


@njit(cache=True, inline="always")
def ring_push(iv, imu_t, t_us):
    """Append sample time t_us; returns its slot. A full ring drops its oldest sample (counted as
    an overflow once the filter runs: before initialisation the ring just keeps the newest)."""
    ni = imu_t.shape[0]
    if iv[IV_COUNT] == ni:
        iv[IV_COUNT] -= 1
        iv[IV_IMU_OVF] += iv[IV_INIT]
    h = iv[IV_HEAD]
    imu_t[h] = t_us
    iv[IV_HEAD] = (h + 1) % ni
    iv[IV_COUNT] += 1
    return h


@njit(cache=True, inline="always")
def ring_drop_through(iv, imu_t, t_us):
    """Drop the buffered samples with sample time ≤ t_us (the horizon starts there)."""
    ni = imu_t.shape[0]
    while iv[IV_COUNT] > 0:
        if imu_t[ring_tail(iv, ni)] > t_us:
            break
        iv[IV_COUNT] -= 1


# --------------------------------------------------------------------------------------------
# measurement queue: slots (mq_t sample time, mq_k kind tag or −1 = free, mq_z, mq_r rows)
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def queue_put(mq_t, mq_k, mq_z, mq_r, tag, t_us, z, r, m):
    """Store a measurement (m values and variances) in a free slot; returns it, or −1 if full."""
    for k in range(mq_t.shape[0]):
        if mq_k[k] < 0:
            mq_k[k] = tag
            mq_t[k] = t_us
            for i in range(m):
                mq_z[k, i] = z[i]
                mq_r[k, i] = r[i]
            return k
    return -1


@njit(cache=True, inline="always")
def queue_oldest_due(mq_t, mq_k, t_us):
    """Slot of the oldest queued measurement with sample time ≤ t_us, or −1."""
    best = -1
    for k in range(mq_t.shape[0]):
        if mq_k[k] >= 0 and mq_t[k] <= t_us and (best < 0 or mq_t[k] < mq_t[best]):
            best = k
    return best


@njit(cache=True, inline="always")
def queue_min(mq_t, mq_k):
    """Earliest sample time in the measurement queue (int64 max when empty)."""
    t = np.iinfo(np.int64).max
    for k in range(mq_t.shape[0]):
        if mq_k[k] >= 0 and mq_t[k] < t:
            t = mq_t[k]
    return t


# --------------------------------------------------------------------------------------------
# bias process noise and the additive blocks of the injection (ESKF, InEKF: b = b̂ + δb)
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def add_bias_noise(P, lay, prm, dt, phi_gm):
    """P += Q_d of the bias blocks (diagonal; error offsets from ``lay``, absent blocks skipped):
    random walks σ²Δt for the gyro and accelerometer bias, hard iron and baro bias; the GNSS
    Gauss-Markov position bias σ²(1 − φ²) with φ = ``phi_gm`` = e^{−Δt/τ} (σ horizontal, σ_d down).
    P (n × n), ``prm`` (N_PARAMS) in P's dtype, ``dt`` the covariance interval (s)."""
    eg, eb = lay[2 * BLK_BG + 1], lay[2 * BLK_BA + 1]
    qbg = prm[PRM_GYRO_BIAS_RW] * prm[PRM_GYRO_BIAS_RW] * dt
    qba = prm[PRM_ACCEL_BIAS_RW] * prm[PRM_ACCEL_BIAS_RW] * dt
    for k in range(3):
        P[eg + k, eg + k] += qbg
        P[eb + k, eb + k] += qba
    em = lay[2 * BLK_MAGB + 1]
    if em >= 0:
        qm = prm[PRM_MAG_BIAS_RW] * prm[PRM_MAG_BIAS_RW] * dt
        for k in range(3):
            P[em + k, em + k] += qm
    eo = lay[2 * BLK_BAROB + 1]
    if eo >= 0:
        P[eo, eo] += prm[PRM_BARO_BIAS_RW] * prm[PRM_BARO_BIAS_RW] * dt
    en = lay[2 * BLK_GNSSB + 1]
    if en >= 0:
        one_m = P.dtype.type(1.0) - phi_gm * phi_gm
        sh = prm[PRM_GNSS_BIAS_SIGMA]
        sd = prm[PRM_GNSS_BIAS_SIGMA_D]
        P[en, en] += sh * sh * one_m
        P[en + 1, en + 1] += sh * sh * one_m
        P[en + 2, en + 2] += sd * sd * one_m


# --------------------------------------------------------------------------------------------
# additive blocks of the injection
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def add_block(x, dx, alpha, lay, b):
    """x[b] += alpha·dx[b] for the additive block ``b`` (3 values; 1 for the baro bias), nothing if
    the layout has no such block. x: nominal (storage offsets lay[2b]), dx: error state (offsets
    lay[2b + 1]); alpha a scalar of x's dtype (1: plain injection, alpha·dx is then dx exactly)."""
    ix, ie = lay[2 * b], lay[2 * b + 1]
    if ix >= 0:
        nb = 1 if b == BLK_BAROB else 3
        for k in range(nb):
            x[ix + k] += alpha * dx[ie + k]


# --------------------------------------------------------------------------------------------
# attitude reset (ESKF, MEKF: right error q = q̂ ⊗ Exp(δθ))
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def attitude_reset(P, ea, d0, d1, d2):
    """P ← G P Gᵀ after injecting δθ = (d0, d1, d2), G = I − [½ δθ]× on the attitude block at ea."""
    n = P.shape[0]
    half = P.dtype.type(0.5)
    h0, h1, h2 = half * d0, half * d1, half * d2
    for j in range(n):      # rows: P[θ,:] ← G P[θ,:]
        a0, a1, a2 = P[ea, j], P[ea + 1, j], P[ea + 2, j]
        P[ea, j] = a0 + h2 * a1 - h1 * a2
        P[ea + 1, j] = -h2 * a0 + a1 + h0 * a2
        P[ea + 2, j] = h1 * a0 - h0 * a1 + a2
    for i in range(n):      # columns: P[:,θ] ← P[:,θ] Gᵀ
        a0, a1, a2 = P[i, ea], P[i, ea + 1], P[i, ea + 2]
        P[i, ea] = a0 + h2 * a1 - h1 * a2
        P[i, ea + 1] = -h2 * a0 + a1 + h0 * a2
        P[i, ea + 2] = h1 * a0 - h0 * a1 + a2
