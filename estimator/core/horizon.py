"""The delayed-horizon engine: IMU ring, measurement queue, horizon advance, gap bridging and the
exact output predictor, shared by the filters that fuse on a delayed horizon (PX4 EKF2's fusion
horizon). Numba, allocation-free, dtype-generic; no filter arithmetic lives here.

**Reverse communication.** The engine decides *what happens next*; the filter does the arithmetic,
in its own operation order, with its own nominal integrator, covariance step and update. A filter's
per-sample kernel is a small driver::

    code, t_prev, g0, g1, g2, a0, a1, a2 = hz_accept(iv, prm, imu_t, imu_f, imu_d, t_us, g0, ..., a2)
    if code <= 0: return code                       # rejected (−1) or buffered before init (0)
    <output predictor: integrate (g, a) into xo over t_us − t_prev>
    while True:
        ev, s, t_a, t_b = hz_next(iv, imu_t, imu_f, mq_t, mq_k, split_gaps)
        if ev == HZ_DONE:   break
        if ev == HZ_SAMPLE: <integrate ring row s into x over (t_a, t_b]; accumulate; decimate>
        if ev == HZ_GAP:    <bridge (t_a, t_b] with the held row s (extra manoeuvre noise)>
        if ev == HZ_FLUSH:  <predict P over the accumulated samples>
        if ev == HZ_FUSE:   <fuse queue slot s at the horizon>; hz_fused(iv, mq_t, mq_k, s)
    if fused: <xo ← x, then for k in range(iv[IV_COUNT]): s, dt_us = hz_replay(iv, imu_t, k): integrate row s>

A driver may also stop at ``HZ_FUSE`` and return to Python (the InEKF does, so its per-sample call
carries no status record): ``hz_next`` and ``hz_due`` are idempotent until ``hz_fused`` frees the
slot, so a later call resumes where it stopped. Every other event is committed when returned.

**The shared contract** (what the four former copies agreed on, now stated once):

* Time is int64 µs of the *sample*. ``iv[IV_T_LAST]`` is the newest accepted IMU sample time, the
  horizon ``iv[IV_T_HOR]`` runs ``iv[IV_DELAY]`` behind it: the horizon integrates every buffered
  sample with sample time ≤ t_last − delay, oldest first.
* IMU samples: a non-finite or out-of-range sample (``imu_sample_ok``) is rejected and counted
  (``n_bad_imu``), nothing else changes. dt ≤ 0 after the first sample: dropped and counted
  (``n_bad_dt``), filter time stays monotonic. dt > ``max_dt_us``: a gap; the sample is buffered
  flagged (``imu_f`` = 1) with the *previous* sample's values held, counted (``n_bad_dt``), and the
  interval is bridged with the held sample; the output predictor integrates the held sample too.
* The ring (``imu_t`` times, ``imu_f`` gap flags, the filter's ``imu_d`` rows of gyro, accel)
  holds the samples after the horizon; before initialisation a full ring drops its oldest sample
  silently, afterwards an overflow is counted (``n_imu_overflow``).
* The queue (``mq_t`` sample times, ``mq_k`` kind tags, −1 = free, ``mq_z``/``mq_r`` rows) takes a
  measurement of a known kind with 1…MAX_MEAS_DIM values unless it is older than the horizon
  (``n_meas_late``) or the queue is full (``n_meas_full``); bad kinds are ``n_meas_bad``.
  ``iv[IV_MQ_MIN]`` is always the earliest queued sample time (int64 max when empty).
* After the horizon reaches a sample time t (``HZ_SAMPLE``, or the end of a gap), every queued
  measurement with sample time ≤ t is due, oldest first (ties: lowest queue slot): ``HZ_FUSE``.
* Gaps, ``split_gaps`` = 1 (ESKF): ``HZ_FLUSH`` first, then the interval is bridged in pieces that
  stop at every queued measurement inside it (``HZ_GAP`` pieces, ``HZ_FUSE`` at each stop), so each
  is fused at its own sample time. ``split_gaps`` = 0 (InEKF, as before the engine): the whole
  interval is one ``HZ_GAP`` and the measurements inside it are fused at its end.
* The output predictor is exact: after any fusion the filter re-integrates the horizon state
  through every buffered sample (``hz_replay``); otherwise it advanced by one sample in the driver.

State: the int vector ``iv`` (slots from params.py) plus ``iv[IV_HZ_PHASE]``, the engine's cursor
between events; a gap sample stays at the ring's tail until the horizon has bridged it.

Packing: every filter's kernel arrays are views of one float buffer and one int64 buffer laid out
by a ``layout.PackPlan`` (ESKF_PACK, INEKF_PACK); the engine's arrays (imu_t, imu_f, mq_t, mq_k in
``ib``; imu_d, mq_z, mq_r in ``fb``) carry the same names in every plan.

Compile time: every function here is inlined at the numba IR level into the filter's driver (one
call site each), so a filter's own fusion code appears once in its per-sample kernel.
"""

from numba import njit

from estimator.core.kernel_common import (
    imu_sample_ok,
    queue_min,
    queue_oldest_due,
    queue_put,
    ring_drop_through,
    ring_push,
    ring_tail,
)
from estimator.core.params import (
    IV_BAD_DT,
    IV_BAD_IMU,
    IV_COUNT,
    IV_COV_N,
    IV_DELAY,
    IV_HZ_PHASE,
    IV_INIT,
    IV_MAX_DT,
    IV_MEAS_BAD,
    IV_MEAS_FULL,
    IV_MEAS_LATE,
    IV_MQ_MIN,
    IV_N_IMU,
    IV_T_HOR,
    IV_T_LAST,
)
from estimator.core.status import MAX_MEAS_DIM

# events returned by hz_next: (event, slot, t_a, t_b)
HZ_DONE = 0       # the horizon has reached t_last − delay (or the ring is empty)
HZ_SAMPLE = 1     # integrate ring row ``slot`` at the horizon over (t_a, t_b]
HZ_GAP = 2        # bridge (t_a, t_b] with the held ring row ``slot`` (gap manoeuvre noise)
HZ_FLUSH = 3      # predict the covariance over the accumulated samples (a split gap starts)
HZ_FUSE = 4       # fuse queue slot ``slot``, at the horizon time t_b (then call hz_fused)

# the engine's cursor, iv[IV_HZ_PHASE]
PH_IDLE = 0       # next: the ring's tail sample, if the horizon may take it
PH_DUE = 1        # a sample time was reached: fuse what is due, then PH_IDLE
PH_GAP = 2        # bridging the gap sample at the ring's tail (split gaps)
PH_GAP_DUE = 3    # a stop inside the gap: fuse what is due, then PH_GAP


@njit(cache=True, inline="always")
def hz_accept(iv, prm, imu_t, imu_f, imu_d, t_us, g0, g1, g2, a0, a1, a2):
    """Check and buffer one IMU sample (values already in the filter dtype).

    Returns (code, t_prev, g0, g1, g2, a0, a1, a2): code −1 = rejected (counted), 0 = buffered
    while not initialised, 1 = buffered, run the output predictor over t_us − t_prev with the
    returned values (the held previous sample across a gap) and then the horizon (``hz_next``)."""
    if not imu_sample_ok(prm, g0, g1, g2, a0, a1, a2):
        iv[IV_BAD_IMU] += 1
        return -1, iv[IV_T_LAST], g0, g1, g2, a0, a1, a2
    dt_us = t_us - iv[IV_T_LAST]
    if dt_us <= 0 and iv[IV_N_IMU] > 0:
        # time went backwards or repeated: drop the sample, keep filter time monotonic
        iv[IV_BAD_DT] += 1
        return -1, iv[IV_T_LAST], g0, g1, g2, a0, a1, a2
    ni = imu_t.shape[0]
    gap = iv[IV_N_IMU] > 0 and dt_us > iv[IV_MAX_DT]
    if gap:
        iv[IV_BAD_DT] += 1
    h = ring_push(iv, imu_t, t_us)      # full: the oldest sample falls off (only before init)
    if gap:
        # a gap or time jump: this sample is not integrated; the interval is bridged with the
        # previous sample held (zero-order hold) and flagged for the gap's extra noise
        hp = (h - 1) % ni
        g0, g1, g2 = imu_d[hp, 0], imu_d[hp, 1], imu_d[hp, 2]
        a0, a1, a2 = imu_d[hp, 3], imu_d[hp, 4], imu_d[hp, 5]
    imu_f[h] = 1 if gap else 0
    imu_d[h, 0] = g0
    imu_d[h, 1] = g1
    imu_d[h, 2] = g2
    imu_d[h, 3] = a0
    imu_d[h, 4] = a1
    imu_d[h, 5] = a2
    t_prev = iv[IV_T_LAST]
    iv[IV_T_LAST] = t_us
    iv[IV_N_IMU] += 1
    if iv[IV_INIT] == 0:
        return 0, t_prev, g0, g1, g2, a0, a1, a2
    return 1, t_prev, g0, g1, g2, a0, a1, a2


@njit(cache=True, inline="always")
def hz_pending(iv, imu_t):
    """True if the horizon has a buffered sample to take (tail sample time ≤ t_last − delay) or
    is in the middle of a step (a gap being bridged, fusions due)."""
    if iv[IV_HZ_PHASE] != PH_IDLE:
        return True
    return iv[IV_COUNT] > 0 and imu_t[ring_tail(iv, imu_t.shape[0])] <= iv[IV_T_LAST] - iv[IV_DELAY]


@njit(cache=True, inline="always")
def hz_due(iv, mq_t, mq_k):
    """Queue slot of the oldest measurement due at the horizon in a due phase, or −1 (and the
    cursor moves on). Idempotent until ``hz_fused`` frees the slot."""
    ph = iv[IV_HZ_PHASE]
    if ph != PH_DUE and ph != PH_GAP_DUE:
        return -1
    t = iv[IV_T_HOR]
    if iv[IV_MQ_MIN] <= t:
        best = queue_oldest_due(mq_t, mq_k, t)
        if best >= 0:
            return best
        iv[IV_MQ_MIN] = queue_min(mq_t, mq_k)
    iv[IV_HZ_PHASE] = PH_IDLE if ph == PH_DUE else PH_GAP
    return -1


@njit(cache=True, inline="always")
def hz_fused(iv, mq_t, mq_k, slot):
    """The filter has fused (or attempted) queue slot ``slot``: free it."""
    mq_k[slot] = -1
    iv[IV_MQ_MIN] = queue_min(mq_t, mq_k)


@njit(cache=True, inline="always")
def hz_next(iv, imu_t, imu_f, mq_t, mq_k, split_gaps):
    """The next thing the filter must do at the horizon: (event, slot, t_a, t_b), see HZ_*."""
    ni = imu_t.shape[0]
    while True:
        ph = iv[IV_HZ_PHASE]
        if ph == PH_DUE or ph == PH_GAP_DUE:
            best = hz_due(iv, mq_t, mq_k)
            if best >= 0:
                return HZ_FUSE, best, mq_t[best], iv[IV_T_HOR]
            continue
        if ph == PH_GAP:
            tail = ring_tail(iv, ni)
            ts = imu_t[tail]
            t_cur = iv[IV_T_HOR]
            if t_cur >= ts:                       # the gap is bridged
                iv[IV_COUNT] -= 1
                iv[IV_HZ_PHASE] = PH_DUE
                continue
            t_next = min(max(iv[IV_MQ_MIN], t_cur), ts)
            if t_next > t_cur:                    # bridge up to the next queued sample time
                iv[IV_T_HOR] = t_next
                if t_next < ts:
                    iv[IV_HZ_PHASE] = PH_GAP_DUE
                return HZ_GAP, tail, t_cur, t_next
            iv[IV_HZ_PHASE] = PH_GAP_DUE          # a measurement is due right here
            continue
        # PH_IDLE
        if iv[IV_COUNT] == 0:
            return HZ_DONE, -1, iv[IV_T_HOR], iv[IV_T_HOR]
        tail = ring_tail(iv, ni)
        ts = imu_t[tail]
        if ts > iv[IV_T_LAST] - iv[IV_DELAY]:
            return HZ_DONE, -1, iv[IV_T_HOR], iv[IV_T_HOR]
        t_a = iv[IV_T_HOR]
        if imu_f[tail] != 0 and split_gaps != 0:
            iv[IV_HZ_PHASE] = PH_GAP
            return HZ_FLUSH, tail, t_a, ts
        iv[IV_COUNT] -= 1
        iv[IV_T_HOR] = ts
        iv[IV_HZ_PHASE] = PH_DUE
        if imu_f[tail] != 0:
            return HZ_GAP, tail, t_a, ts
        return HZ_SAMPLE, tail, t_a, ts


@njit(cache=True, inline="always")
def hz_replay(iv, imu_t, k):
    """The output predictor's k-th buffered sample after the horizon (k < iv[IV_COUNT]):
    (ring row, dt_us from the previous one, the horizon for k = 0)."""
    ni = imu_t.shape[0]
    tail = ring_tail(iv, ni)
    s = (tail + k) % ni
    t_prev = iv[IV_T_HOR] if k == 0 else imu_t[(tail + k - 1) % ni]
    return s, imu_t[s] - t_prev


@njit(cache=True, inline="always")
def hz_push(iv, mq_t, mq_k, mq_z, mq_r, kind, t_us, z, r, m, max_kind):
    """Queue a measurement with its sample time. Returns 0, or −1 (older than the horizon),
    −2 (queue full), −3 (kind outside 0…max_kind or bad dimension); each reject is counted."""
    if kind < 0 or kind > max_kind or m < 1 or m > MAX_MEAS_DIM:
        iv[IV_MEAS_BAD] += 1
        return -3
    if iv[IV_INIT] != 0 and t_us < iv[IV_T_HOR]:
        iv[IV_MEAS_LATE] += 1
        return -1
    if queue_put(mq_t, mq_k, mq_z, mq_r, kind, t_us, z, r, m) < 0:
        iv[IV_MEAS_FULL] += 1
        return -2
    if t_us < iv[IV_MQ_MIN]:
        iv[IV_MQ_MIN] = t_us
    return 0


@njit(cache=True, inline="always")
def hz_start(iv, imu_t, mq_t, mq_k, t_us):
    """The filter state is valid at sample time t_us: that is the horizon. Buffered samples at or
    before it are dropped; the caller then re-runs the output predictor (``hz_replay``)."""
    ring_drop_through(iv, imu_t, t_us)
    iv[IV_T_HOR] = t_us
    iv[IV_INIT] = 1
    iv[IV_COV_N] = 0
    iv[IV_HZ_PHASE] = PH_IDLE
    iv[IV_MQ_MIN] = queue_min(mq_t, mq_k)

