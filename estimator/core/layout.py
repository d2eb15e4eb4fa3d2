"""State layouts: the one place where error-state and nominal-state indices come from.

A layout is an ordered list of blocks (name, storage dim, tangent dim, unit). From it we derive
slices into the nominal vector ``x`` (storage) and the error vector ``dx`` (tangent), and a
small int64 array ``lay`` that compiled kernels read their offsets from (-1 = block absent).
Kernels never hard-code an index number: they read ``lay[BLK_*]``.

PX4 generates its ``state.h`` the same way; ArduPilot's hand-kept index comments are what we
avoid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Every block any ESKF layout may hold, in kernel order. The value is the slot in ``lay``:
# lay[2*slot] = nominal offset, lay[2*slot+1] = error-state offset.
BLOCK_SLOTS = (
    "att",        # q_nb (4) / δθ body-frame rotation error (3), rad
    "vel",        # v_ned_mps (3)
    "pos",        # p_ned_m (3)
    "gyro_bias",  # b_gyr_rps (3)
    "accel_bias",  # b_acc_mps2 (3)
    "mag_bias",   # hard iron b_mag_gauss, body frame (3)
    "baro_bias",  # b_baro_m (1)
    "gnss_bias",  # Gauss-Markov GNSS position error b_gnss_ned_m (3)
    "comp",       # storage only (no error state): Kahan compensation of q, v, p, see below
)
BLK = {name: i for i, name in enumerate(BLOCK_SLOTS)}
BLK_ATT, BLK_VEL, BLK_POS, BLK_BG, BLK_BA, BLK_MAGB, BLK_BAROB, BLK_GNSSB, BLK_COMP = range(len(BLOCK_SLOTS))
BLK_POSC = BLK_COMP   # old name (position-only compensation), kept while callers migrate


@dataclass(frozen=True)
class Block:
    name: str
    nx: int      # storage dimension in the nominal state
    ndx: int     # tangent (error-state) dimension
    unit: str


# Attitude, velocity and position are integrated with compensated (Kahan) summation, whose
# low-order parts live in the storage-only ``comp`` block [q(4), v(3), p(3)]. In float32 the
# 1 kHz increments are 10⁻⁴…10⁻⁶ of the values they are added to (30 km from home one ulp is
# 4 mm while a step moves 5 cm), and plain summation loses a measurable part of them.
CORE15 = (
    Block("att", 4, 3, "rad"),
    Block("vel", 3, 3, "m/s"),
    Block("pos", 3, 3, "m"),
    Block("gyro_bias", 3, 3, "rad/s"),
    Block("accel_bias", 3, 3, "m/s^2"),
    Block("comp", 10, 0, "-"),
)
OPTIONAL = {
    "mag_bias": Block("mag_bias", 3, 3, "gauss"),
    "baro_bias": Block("baro_bias", 1, 1, "m"),
    "gnss_bias": Block("gnss_bias", 3, 3, "m"),
}


class StateLayout:
    """Ordered blocks with derived offsets.

    Attributes: ``nx`` (nominal length), ``ndx`` (error-state length), ``x[name]`` and
    ``dx[name]`` (slices), ``lay`` (int64 array of 2*len(BLOCK_SLOTS) offsets for kernels).
    """

    def __init__(self, name: str, blocks: tuple[Block, ...]):
        names = [b.name for b in blocks]
        if len(set(names)) != len(names):
            raise ValueError(f"layout {name}: duplicate block")
        for b in blocks:
            if b.name not in BLK:
                raise ValueError(f"layout {name}: unknown block {b.name!r}")
        self.name = name
        self.blocks = blocks
        self.x: dict[str, slice] = {}
        self.dx: dict[str, slice] = {}
        ix = idx = 0
        for b in blocks:
            self.x[b.name] = slice(ix, ix + b.nx)
            self.dx[b.name] = slice(idx, idx + b.ndx)
            ix += b.nx
            idx += b.ndx
        self.nx, self.ndx = ix, idx
        lay = np.full(2 * len(BLOCK_SLOTS), -1, dtype=np.int64)
        for b in blocks:
            lay[2 * BLK[b.name]] = self.x[b.name].start
            lay[2 * BLK[b.name] + 1] = self.dx[b.name].start
        self.lay = lay

    def has(self, name: str) -> bool:
        return name in self.x

    def block_ndx(self) -> np.ndarray:
        """Tangent dimension of every slot in BLOCK_SLOTS order (0 where absent)."""
        out = np.zeros(len(BLOCK_SLOTS), dtype=np.int64)
        for b in self.blocks:
            out[BLK[b.name]] = b.ndx
        return out

    def error_labels(self) -> list[str]:
        """One label per error-state index, e.g. ``att[0]``, for reports and debugging."""
        return [f"{b.name}[{i}]" for b in self.blocks for i in range(b.ndx)]

    def __repr__(self) -> str:
        return f"StateLayout({self.name}, nx={self.nx}, ndx={self.ndx})"


def eskf_layout(name: str) -> StateLayout:
    """Named ESKF layouts. ``eskf`` is the default 22-state filter, ``eskf15`` the plain core."""
    if name == "eskf15":
        return StateLayout("eskf15", CORE15)
    if name == "eskf":
        return StateLayout("eskf", CORE15 + (OPTIONAL["mag_bias"], OPTIONAL["baro_bias"], OPTIONAL["gnss_bias"]))
    raise ValueError(f"unknown ESKF layout {name!r}")


MEKF6 = tuple(b for b in CORE15 if b.name in ("att", "gyro_bias"))


def mekf_layout(accel_bias: bool = False) -> StateLayout:
    """The MEKF's layouts: ``mekf`` = q_nb / δθ (right, body frame) and the gyro bias, 6 error
    states; with ``accel_bias`` (``mekf_ba``) + the accelerometer bias, 9. The blocks are the
    ESKF's (same names, sizes and slots), so the shared measurement models read either."""
    if accel_bias:
        return StateLayout("mekf_ba", MEKF6 + tuple(b for b in CORE15 if b.name == "accel_bias"))
    return StateLayout("mekf", MEKF6)


# ---------------------------------------------------------------------------------------------
# Packed kernel buffers. Numba's dispatcher unboxes every argument of a call from Python (~0.1–0.3
# µs per array), so at the µs scale a filter's kernel arrays live in one float buffer ``fb`` (filter
# dtype) and one int64 buffer ``ib``. The head of ``ib`` is a header of (offset, length, columns) per
# named array; the Python class keeps numpy views, the kernels carve the same views back. The slot
# of every array is generated from the name tuples below, never written by hand.
# ---------------------------------------------------------------------------------------------
HDR_STRIDE = 3     # header words per array: offset, length (elements), columns (1 for a vector)


class PackPlan:
    """Named arrays inside ``fb`` (floats) and ``ib`` (int64, after the header).

    ``float_names``/``int_names`` fix the slots (float slot k, int slot len(float_names) + j);
    ``slot[name]`` gives them. ``allocate(dtype, shapes)`` builds the buffers for given shapes
    (``(length,)`` or ``(rows, cols)``) and returns ``(fb, ib, views)``.
    """

    def __init__(self, float_names: tuple[str, ...], int_names: tuple[str, ...]):
        names = float_names + int_names
        if len(set(names)) != len(names):
            raise ValueError("pack plan: duplicate array name")
        self.float_names, self.int_names = float_names, int_names
        self.slot = {name: i for i, name in enumerate(names)}
        self.header_len = HDR_STRIDE * len(names)

    def allocate(self, dtype, shapes: dict[str, tuple[int, ...]]):
        ib_len = self.header_len + sum(int(np.prod(shapes[k])) for k in self.int_names)
        fb = np.zeros(sum(int(np.prod(shapes[k])) for k in self.float_names), dtype)
        ib = np.zeros(ib_len, np.int64)
        views = {}
        o_f, o_i = 0, self.header_len
        for name in self.float_names + self.int_names:
            shape = tuple(int(s) for s in shapes[name])
            ln = int(np.prod(shape))
            cols = shape[1] if len(shape) == 2 else 1
            is_f = name in self.float_names
            o = o_f if is_f else o_i
            s = HDR_STRIDE * self.slot[name]
            ib[s], ib[s + 1], ib[s + 2] = o, ln, cols
            buf = fb if is_f else ib
            views[name] = buf[o:o + ln].reshape(shape)
            if is_f:
                o_f += ln
            else:
                o_i += ln
        return fb, ib, views


# The ESKF's packed arrays (eskf/kernels.py carves them; eskf.py owns them). In every plan ``attempts``
# and ``attempt_head`` are the fusion-attempt ring (core/attempts.py), int64 words like ``status``.
ESKF_PACK = PackPlan(
    ("x", "xo", "prm", "acc", "var_min", "var_max", "P", "Pw", "imu_d", "mq_z", "mq_r", "wk"),
    ("lay", "iv", "imu_t", "mq_t", "mq_k", "hcols", "status", "imu_f", "attempts", "attempt_head"),
)

# The InEKF's packed arrays (inekf/kernels.py carves them; inekf/filter.py owns them). xc, xoc: the
# Kahan compensation of v and p for x and xo; acc holds the covariance accumulators and the origin.
INEKF_PACK = PackPlan(
    ("x", "xo", "xc", "xoc", "acc", "prm", "var_min", "var_max", "P", "wk", "imu_d", "mq_z", "mq_r"),
    ("lay", "iv", "imu_t", "imu_f", "mq_t", "mq_k", "hcols", "attempts", "attempt_head"),
)

# The MEKF's packed arrays (mekf/kernels.py carves them; mekf/filter.py owns them). Its matrices are
# row blocks n_cols(n) wide (mekf.kernels.buffer_shapes); its attitude history replaces the IMU ring.
MEKF_PACK = PackPlan(
    ("x", "prm", "acc", "wk", "var_min", "var_max", "P", "hist_q", "mq_z", "mq_r", "wm", "hist_a"),
    ("lay", "iv", "hist_t", "mq_t", "mq_k", "hcols", "status", "attempts", "attempt_head"),
)
