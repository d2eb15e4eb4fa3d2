"""The delayed-horizon engine (estimator/core/horizon.py) on its own: the event sequence a filter's
driver sees, with no filter arithmetic (a recording driver stands in for the filter)."""

import numpy as np
import pytest

from estimator.core import horizon as H
from estimator.core.params import IV, PRM, new_ints, new_params

NI, NQ = 64, 8
G = np.array([0.01, -0.02, 0.03])
A = np.array([0.1, 0.2, -9.8])


class Engine:
    """The engine's arrays and a driver that records what it is told to do."""

    def __init__(self, delay_us=5_000, max_dt_us=20_000, split=1):
        self.iv = new_ints()
        self.iv[IV["delay_us"]] = delay_us
        self.iv[IV["max_dt_us"]] = max_dt_us
        self.iv[IV["cov_decim"]] = 10
        self.prm = new_params(np.float64)
        self.prm[PRM["gyro_limit"]] = 30.0
        self.prm[PRM["accel_limit"]] = 200.0
        self.imu_t = np.zeros(NI, np.int64)
        self.imu_f = np.zeros(NI, np.int64)
        self.imu_d = np.zeros((NI, 6))
        self.mq_t = np.zeros(NQ, np.int64)
        self.mq_k = np.full(NQ, -1, np.int64)
        self.mq_z = np.zeros((NQ, 6))
        self.mq_r = np.ones((NQ, 6))
        self.split = split
        self.events = []

    def imu(self, t_us, g=G, a=A, stop_at_fuse=False):
        code, t_prev, *ga = H.hz_accept(self.iv, self.prm, self.imu_t, self.imu_f, self.imu_d, t_us, *g, *a)
        if code <= 0:
            return code, None
        return code, (t_prev, ga, self.run(stop_at_fuse))

    def run(self, stop_at_fuse=False):
        out = []
        while True:
            ev, s, t_a, t_b = H.hz_next(self.iv, self.imu_t, self.imu_f, self.mq_t, self.mq_k, self.split)
            if ev == H.HZ_DONE:
                break
            if ev == H.HZ_FUSE:
                if stop_at_fuse:
                    out.append(("stop", int(self.mq_t[s]), int(t_b)))
                    break
                out.append(("fuse", int(self.mq_k[s]), int(self.mq_t[s]), int(t_b)))
                H.hz_fused(self.iv, self.mq_t, self.mq_k, s)
            elif ev == H.HZ_FLUSH:
                out.append(("flush",))
            else:
                out.append(("sample" if ev == H.HZ_SAMPLE else "gap", int(t_a), int(t_b), bool(self.imu_f[s])))
        self.events += out
        return out

    def push(self, kind, t_us):
        return H.hz_push(self.iv, self.mq_t, self.mq_k, self.mq_z, self.mq_r, kind, t_us,
                         np.zeros(6), np.ones(6), 1, 5)

    def start(self, t_us):
        H.hz_start(self.iv, self.imu_t, self.mq_t, self.mq_k, t_us)

    def replay(self):
        return [H.hz_replay(self.iv, self.imu_t, k) for k in range(self.iv[IV["imu_count"]])]


def _started(**kw):
    e = Engine(**kw)
    for t in range(1_000, 11_000, 1_000):
        assert e.imu(t)[0] == 0          # buffered, not initialised
    e.start(3_000)                       # samples ≤ 3 ms dropped, 4..10 ms wait for the horizon
    return e


def test_horizon_runs_delay_behind_and_fuses_at_the_sample_time():
    e = _started()
    code, (t_prev, _, ev) = e.imu(11_000)
    assert code == 1 and t_prev == 10_000
    # t_last − delay = 6 ms: the horizon takes 4, 5, 6 ms, each over its own interval
    assert ev == [("sample", 3_000, 4_000, False), ("sample", 4_000, 5_000, False), ("sample", 5_000, 6_000, False)]
    assert e.iv[IV["t_horizon_us"]] == 6_000
    assert e.push(2, 6_500) == 0 and e.push(3, 7_000) == 0 and e.push(0, 6_000 - 1) == -1   # the last: late
    assert e.iv[IV["n_meas_late"]] == 1
    ev = e.imu(12_000)[1][2]
    assert ev == [("sample", 6_000, 7_000, False), ("fuse", 2, 6_500, 7_000), ("fuse", 3, 7_000, 7_000)]
    assert e.iv[IV["meas_queue_min_us"]] == np.iinfo(np.int64).max


def test_output_predictor_replays_every_buffered_sample_from_the_horizon():
    e = _started()
    e.imu(11_000)
    rows = e.replay()
    # after the horizon (6 ms): 7, 8, 9, 10, 11 ms, intervals from the horizon then sample to sample
    assert [int(e.imu_t[s]) for s, _ in rows] == [7_000, 8_000, 9_000, 10_000, 11_000]
    assert [int(dt) for _, dt in rows] == [1_000] * 5
    assert sum(int(dt) for _, dt in rows) == e.iv[IV["t_last_imu_us"]] - e.iv[IV["t_horizon_us"]]


def test_bad_samples_rejected_and_counted_without_touching_the_ring():
    e = _started()
    e.imu(11_000)
    ring = (e.imu_t.copy(), e.imu_d.copy(), e.iv.copy())
    assert e.imu(11_000)[0] == -1                       # repeated time
    assert e.imu(10_500)[0] == -1                       # out of order
    assert e.imu(12_000, g=np.array([np.nan, 0, 0]))[0] == -1
    assert e.imu(12_000, a=np.array([0, 0, -1e4]))[0] == -1
    assert np.array_equal(e.imu_t, ring[0]) and np.array_equal(e.imu_d, ring[1])
    assert e.iv[IV["n_bad_dt"]] == ring[2][IV["n_bad_dt"]] + 2
    assert e.iv[IV["n_bad_imu"]] == ring[2][IV["n_bad_imu"]] + 2


@pytest.mark.parametrize("split", [1, 0])
def test_a_gap_is_bridged_with_the_held_sample_and_stops_at_measurements_inside_it(split):
    e = _started(split=split)
    e.imu(11_000, g=np.array([0.5, 0.0, 0.0]))
    e.push(2, 30_000)                                   # inside the coming gap 11 → 61 ms
    e.push(1, 45_000)
    code, (t_prev, ga, ev) = e.imu(61_000, g=np.array([9.0, 9.0, 9.0]))
    assert code == 1 and t_prev == 11_000
    assert ga[:3] == [0.5, 0.0, 0.0]                    # the output predictor gets the held sample
    assert e.iv[IV["n_bad_dt"]] == 1
    assert [x[0] for x in ev] == ["sample"] * 5         # 7..11 ms; the gap sample waits for the horizon
    for t in range(62_000, 66_000, 1_000):
        assert e.imu(t)[1][2] == []
    ev = e.imu(66_000)[1][2]                            # t_last − delay reaches the gap sample (61 ms)
    if split:
        assert ev == [("flush",), ("gap", 11_000, 30_000, True), ("fuse", 2, 30_000, 30_000),
                      ("gap", 30_000, 45_000, True), ("fuse", 1, 45_000, 45_000),
                      ("gap", 45_000, 61_000, True)]
    else:
        assert ev == [("gap", 11_000, 61_000, True), ("fuse", 2, 30_000, 61_000), ("fuse", 1, 45_000, 61_000)]
    assert e.iv[IV["t_horizon_us"]] == 61_000 and e.iv[IV["hz_phase"]] == H.PH_IDLE
    assert e.imu(67_000)[1][2] == [("sample", 61_000, 62_000, False)]


def test_fuse_event_is_idempotent_until_fused_so_a_driver_can_resume():
    e = _started()
    e.imu(11_000)
    e.push(2, 7_000)
    e.push(3, 7_000)
    ev = e.imu(12_000, stop_at_fuse=True)[1][2]
    assert ev == [("sample", 6_000, 7_000, False), ("stop", 7_000, 7_000)]
    again = e.run(stop_at_fuse=True)                     # asked again: the same measurement
    assert again == [("stop", 7_000, 7_000)]
    assert e.run() == [("fuse", 2, 7_000, 7_000), ("fuse", 3, 7_000, 7_000)]
    assert e.iv[IV["hz_phase"]] == H.PH_IDLE


def test_queue_full_and_bad_kind_are_counted():
    e = _started()
    for k in range(NQ):
        assert e.push(1, 20_000 + k) == 0
    assert e.push(1, 30_000) == -2 and e.iv[IV["n_meas_full"]] == 1
    assert e.push(9, 30_000) == -3 and e.iv[IV["n_meas_bad"]] == 1
    assert e.iv[IV["meas_queue_min_us"]] == 20_000
