"""The run's recorder: the 10 ms rows (truth and the published estimate at the same t_us), external truth,
and the NEES logs (the firmware's horizon state + P at 10 Hz, the sensors' error truth per block).

Rows are preallocated for the run: ``t_us`` (int64), truth ``q_nb`` [w,x,y,z], ``p_ned_m``, ``v_ned_mps``,
and the firmware's published snapshot (``firmware_sim.firmware.SNAP`` layout, NaN before alignment) with a
``valid`` flag (the filter was initialised). With an external simulator that sends its ground truth
(``hil_tcp``) the truth rows are the simulator's and the NEES logs are dropped (``truth_source``).
"""

from __future__ import annotations

import numpy as np

from firmware_sim.firmware import SNAP, SNAP_LEN

from .external_truth import NEES_OFF_NOTE, ExternalTruth
from .truth import quat_to_euler_zyx

LOG_PERIOD_US = 10_000
CONSISTENCY_PERIOD_US = 100_000   # 10 Hz NEES epochs


class Recorder:
    def __init__(self, n_ticks: int, tick_us: int, fw, ext_truth: ExternalTruth | None, error_truth, *,
                 consistency: bool, smooth: bool):
        """``ext_truth``: an external simulator's truth rows (hil_tcp) or None; ``error_truth``: the sensors'
        ``ErrorTruthLog`` (fed by ``after_block``) or a recorded, complete one (a replay never calls it)."""
        n = self.n_rows = n_ticks * tick_us // LOG_PERIOD_US
        self.t_us = np.zeros(n, np.int64)
        self.tr_q = np.zeros((n, 4))
        self.tr_p = np.zeros((n, 3))
        self.tr_v = np.zeros((n, 3))
        self.es_row = np.full((n, SNAP_LEN), np.nan)     # the published snapshot
        self.valid = np.zeros(n, bool)
        self._est: list = []        # (row, snapshot list) of the current block (a snapshot list is never mutated)
        self._tb = None             # the block whose truth rows are in
        self.i = 0
        self.fw = fw
        self._snapshot = fw.snapshot
        self.ext_truth = ext_truth                               # None unless hil_tcp
        self.input_log = fw.open_input_log() if smooth else None
        self.state_log = fw.open_state_log(n_ticks * tick_us // CONSISTENCY_PERIOD_US + 1) if consistency else None
        self.truth_log = error_truth if self.state_log is not None else None

    def after_block(self, tb) -> None:
        if self.truth_log is not None:
            self.truth_log.after_block(tb)

    def row(self, t_us: int, tb, k: int) -> None:
        """The 10 ms row at ``t_us`` (row ``k`` of the plant block ``tb``); the 10 Hz NEES epoch on its multiples.

        The harness calls it at every 10 ms tick of each block, in order (hil/run.py ``_loop``): the truth
        columns of a block are copied at its first row, in one slice per column (four row copies per row
        were most of the recorder's cost); the estimate is kept as the published snapshot list.
        """
        if self.state_log is not None and t_us % CONSISTENCY_PERIOD_US == 0:
            self.state_log.record(t_us)
        i = self.i
        if i >= self.n_rows:
            return
        if tb is not self._tb:
            self._flush_estimates()
            self._block_truth(tb, i)
        if self.ext_truth is not None:
            self.ext_truth.record(i, t_us)
        if self.fw.initialised:
            self._est.append((i, self._snapshot()))
        self.i = i + 1

    def _flush_estimates(self) -> None:
        """The estimate rows kept since the last flush into their arrays (once per block: memory stays flat)."""
        if self._est:
            rows = [i for i, _ in self._est]
            self.valid[rows] = True
            self.es_row[rows] = [snap for _, snap in self._est]
            self._est.clear()

    def _block_truth(self, tb, i0: int) -> None:
        """The truth rows of the block's 10 ms ticks, rows ``i0`` on (as many as the run has left)."""
        self._tb = tb
        sel = np.flatnonzero(tb.t_us % LOG_PERIOD_US == 0)[:self.n_rows - i0]
        rows = slice(i0, i0 + sel.size)
        self.t_us[rows] = tb.t_us[sel]
        self.tr_q[rows] = tb.q_nb[sel]
        self.tr_p[rows] = tb.p_ned_m[sel]
        self.tr_v[rows] = tb.v_ned_mps[sel]

    def finish(self) -> dict:
        """The recorded rows as the result's arrays: t_us, truth, estimate, valid, truth_source, nees_note, logs."""
        n = self.i
        self._flush_estimates()
        tr_q, tr_p, tr_v = self.tr_q[:n], self.tr_p[:n], self.tr_v[:n]
        es_q, es_v, es_p, es_se, es_sp = (np.ascontiguousarray(self.es_row[:n, SNAP[k]])
                                          for k in ("q", "v", "p", "sig_e", "sig_p"))
        valid = self.valid[:n]
        state_log, truth_log = self.state_log, self.truth_log
        truth_source, nees_note = "plant", None
        if self.ext_truth is not None and self.ext_truth.received:   # the simulator's ground truth replaces the plant's
            tr_q, tr_p, tr_v = self.ext_truth.arrays(n)
            state_log = truth_log = None
            truth_source, nees_note = "simulator", NEES_OFF_NOTE
        truth = {"q": tr_q, "euler_deg": np.degrees(np.column_stack(quat_to_euler_zyx(tr_q))), "p": tr_p, "v": tr_v}
        est_e = np.full((n, 3), np.nan)
        if valid.any():
            est_e[valid] = np.degrees(np.column_stack(quat_to_euler_zyx(es_q[valid])))
        estimate = {"q": es_q, "euler_deg": est_e, "p": es_p, "v": es_v,
                    "sigma_euler_deg": np.degrees(es_se), "sigma_p": es_sp}
        return {"t_us": self.t_us[:n], "truth": truth, "estimate": estimate, "valid": valid,
                "truth_source": truth_source, "nees_note": nees_note,
                "state_log": state_log.arrays() if state_log is not None else None,
                "error_truth": truth_log, "input_log": self.input_log}
