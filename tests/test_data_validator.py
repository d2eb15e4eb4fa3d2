"""firmware_sim.data_validator: bit-identical repeats are not fused, a stuck sensor is stale, a silent one times out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.data_validator import DataValidator, sensor_validators

PERIOD_US = 20_000        # a 50 Hz sensor


def feed(v: DataValidator, values, t0_us=0, period_us=PERIOD_US):
    """put() each value at t0 + k·period; returns the accept flags and the stale flag after each."""
    fused, stale = [], []
    for k, x in enumerate(values):
        fused.append(v.put(t0_us + k * period_us, x))
        stale.append(v.stale)
    return fused, stale


def test_noisy_samples_are_all_fused_and_never_stale():
    v = DataValidator("mag")
    rng = np.random.default_rng(3)
    fused, stale = feed(v, [np.array([0.2, 0.01, 0.43]) + 0.005 * rng.standard_normal(3) for _ in range(3000)])
    assert all(fused) and not any(stale)
    assert v.n_samples == 3000 and v.n_repeats == 0 and v.n_stale == 0


def test_a_stuck_value_is_not_fused_and_goes_stale_within_half_a_second_at_50_hz():
    v = DataValidator("mag")
    good = [np.array([0.2, 0.01, 0.43 + 1e-3 * k]) for k in range(10)]
    stuck = [good[-1].copy() for _ in range(100)]           # fresh objects, same bits (a re-published reading)
    fused, stale = feed(v, good + stuck)
    assert all(fused[:10]) and not any(fused[10:])          # only the value's first sample is fused
    first_stale = stale.index(True)
    # the value first appeared at sample 9 (t = 180 ms); stale once 0.5 s of repeats have passed
    assert (first_stale - 9) * PERIOD_US == 500_000
    assert v.n_repeats == v.n_withheld == 100 and v.n_stale == 1 and v.repeats == 100


def test_the_first_changed_sample_clears_stale_and_is_fused():
    v = DataValidator("baro")
    fused, stale = feed(v, [100.0, 100.5] + [100.5] * 40 + [100.7, 100.9])
    assert stale[41] and not stale[42] and not stale[43]
    assert fused[42] and fused[43]
    assert [s for _, s in v.events] == [True, False]
    rep = v.report()
    assert rep["stale_events"] == 1 and rep["repeats"] == 40 and rep["not_fused"] == 40 and rep["stale"] is False
    assert [e["stale"] for e in rep["transitions"]] == [True, False]


def test_a_slow_sensor_needs_min_repeats_and_is_flagged_within_one_second():
    v = DataValidator("gnss")                                # 5 Hz: 0.5 s is 2.5 periods
    p, vel = np.array([10.0, 20.0, -300.0]), np.array([51.4, 0.0, 0.0])
    fused, stale = [], []
    for k in range(6):
        fused.append(v.put(k * 200_000, p, vel))
        stale.append(v.stale)
    assert fused == [True] + [False] * 5
    # three repeats (0.6 s after the value first appeared): stale, well within 1 s
    assert stale == [False, False, False, True, True, True]


def test_one_accidental_repeat_of_a_quantised_value_is_not_stale():
    v = DataValidator("mag")
    fused, stale = feed(v, [5.0, 5.0, 6.0, 6.0, 6.0, 7.0])
    assert fused == [True, False, True, False, False, True] and not any(stale)


def test_a_scalar_sensor_fuses_its_repeats_until_it_is_stale():
    v = DataValidator("baro", fuse_repeats=True)
    fused, stale = feed(v, [5.0, 5.0, 6.0] + [6.0] * 40 + [7.0])
    assert fused[:3] == [True] * 3 and not stale[1]                  # an accidental repeat: fused
    k = stale.index(True)
    assert all(fused[:k]) and not any(fused[k:-1]) and fused[-1]     # withheld from the stale sample on
    assert k == 2 + 25 and v.n_repeats == 41 and v.n_withheld == 43 - k


def test_values_are_compared_bit_for_bit():
    v = DataValidator("mag")
    assert v.put(0, np.array([0.1, 0.2, 0.3]))
    assert v.put(20_000, np.array([0.1, 0.2, np.nextafter(0.3, 1.0)]))   # one ulp: a new value
    assert not v.put(40_000, np.array([0.1, 0.2, math.nan]))            # non-finite: rejected, not a repeat
    assert not v.put(60_000, np.array([0.1, 0.2, math.nan]))
    assert v.put(80_000, np.array([0.1, 0.2, 0.3]))                     # new against the last finite value
    assert v.n_repeats == 0 and v.n_nonfinite == 2 and v.n_samples == 3


def test_a_nonfinite_or_out_of_range_sample_leaves_no_trace():
    """Issue 17 (NaN/Inf bursts): a rejected sample must leave the check as if it never arrived: it
    refreshes no timeout, clears no stale flag, and is not the value the next sample is compared with."""
    v = DataValidator("mag", max_abs=20.0)
    x = np.array([0.1, 0.2, 0.3])
    for k in range(30):                                   # stuck for 0.58 s at 50 Hz: stale
        v.put(k * 20_000, x)
    assert v.stale and v.n_stale == 1
    for k, bad in enumerate((math.nan, math.inf, -math.inf, 65504.0, -25.0)):
        assert not v.put(600_000 + k * 20_000, np.array([0.1, bad, 0.3]))
    assert v.stale and v.n_nonfinite == 3 and v.n_out_of_range == 2
    assert not v.put(700_000, x)                          # still the same stuck value: a repeat
    assert v.n_samples == 31 and v.n_repeats == 30
    assert not v.put(1_500_000, np.array([math.nan] * 3))     # refreshes no timeout
    assert v.timed_out(1_700_001) and not DataValidator("mag").put(0, np.array([math.inf, 0.0, 0.0]))
    assert v.report()["nonfinite"] == 4 and v.report()["out_of_range"] == 2


def test_timeout_after_silence_is_flagged_and_counted_once():
    v = DataValidator("mag", timeout_us=1_000_000)
    assert not v.timed_out(5_000_000)                      # nothing seen yet: not a timeout
    v.put(1_000_000, np.zeros(3))
    assert not v.timed_out(2_000_000)
    assert v.timed_out(2_000_001) and v.timed_out(2_500_000)
    v.put(2_600_000, np.ones(3))
    assert not v.timed_out(2_700_000)
    assert v.n_timeouts == 1


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="min_repeats"):
        DataValidator("mag", min_repeats=0)


def test_one_validator_per_sensor():
    vs = sensor_validators()
    assert sorted(vs) == ["baro", "gnss", "imu", "mag"] and all(v.name == k for k, v in vs.items())
    assert vs["imu"].fuse_repeats and vs["baro"].fuse_repeats and not vs["mag"].fuse_repeats
    assert vs["mag"].max_abs == 20.0 and vs["imu"].max_abs == vs["gnss"].max_abs == float("inf")
