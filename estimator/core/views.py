"""Read-only views of a navigation filter's published state, shared by ``Eskf`` and ``Inekf``.

The mixin needs ``xo`` (the current-time nominal state, storage order of ``layout``), ``P``,
``iv`` (the int vector of params.py) and ``layout``. Views are not writeable, so callers cannot
change filter state by accident; they follow the filter as it runs (no copies).
"""

from __future__ import annotations

from estimator.core.params import INT_NAMES, IV


class NavStateViews:
    """q_nb, v_ned_mps, p_ned_m, covariance, block(name) and counters() of a filter."""

    @staticmethod
    def _ro(a):
        v = a.view()
        v.flags.writeable = False
        return v

    @property
    def initialised(self) -> bool:
        return bool(self.iv[IV["initialised"]])

    @property
    def q_nb(self):
        return self._ro(self.xo[self.layout.x["att"]])

    @property
    def v_ned_mps(self):
        return self._ro(self.xo[self.layout.x["vel"]])

    @property
    def p_ned_m(self):
        return self._ro(self.xo[self.layout.x["pos"]])

    @property
    def covariance(self):
        return self._ro(self.P)

    def block(self, name: str):
        """Read-only view of a nominal block of the published state (e.g. ``gyro_bias``)."""
        return self._ro(self.xo[self.layout.x[name]])

    def counters(self) -> dict[str, int]:
        return {k: int(self.iv[IV[k]]) for k in INT_NAMES if k.startswith("n_")}
