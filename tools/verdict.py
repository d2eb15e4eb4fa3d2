"""Warnings on a run's report: consistency far outside its bounds, a sensor mostly rejected, resets.

``run_warnings(report)`` reads the dict of ``tools.report.build_report`` and returns one sentence
per problem (no prefix, no newline); build_report stores them as ``report["warnings"]`` and the CLI
prints each as ``  warning: ...``. The thresholds are deliberately loose: they flag a run whose
figures cannot be trusted (a diverged or grossly inconsistent filter), not a marginal one; the
χ² bounds in report.json are the fine test.
"""

from __future__ import annotations

NEES_FACTOR = 10.0          # mean NEES above this × its dof (the 95 % bound of one epoch is ~2× dof)
REJECTED_FRACTION = 0.5     # more than this share of a sensor's samples rejected by the gate
# health counter → what it counts (firmware_sim.health.AID_EVENTS)
_AID_TEXT = (
    ("gnss_pos_resets", "position reset to GNSS"),
    ("gnss_vel_resets", "velocity reset to GNSS"),
    ("mag_heading_fallbacks", "magnetometer fallback to heading only"),
    ("mag_faults", "magnetometer fault (not fused)"),
)


def _plural(n: int, what: str) -> str:
    return f"{n} {what}" if n == 1 else f"{n} × {what}"


def run_warnings(report: dict) -> list[str]:
    """One warning string per problem of the run described by ``report`` (empty when none)."""
    out = []
    for subset, v in (report.get("nees") or {}).items():
        mean, dof = v.get("mean"), v.get("dof")
        if mean is not None and dof and mean > NEES_FACTOR * dof:
            out.append(f"NEES {subset} {mean:.3g} is {mean / dof:.0f}× its {dof} dof: the filter is far more "
                       f"confident than its errors allow")
            break                                   # one line: the subsets nest, the first says it
    for kind, rec in (report.get("fusion") or {}).items():
        n = rec.get("fused", 0) + rec.get("rejected", 0)
        if n and rec.get("rejected", 0) > REJECTED_FRACTION * n:
            out.append(f"{kind}: {rec['rejected']} of {n} samples rejected by the gate")
    counters = (report.get("health") or {}).get("counters") or {}
    events = [_plural(int(counters[c]), text) for c, text in _AID_TEXT if counters.get(c)]
    if events:
        out.append("aiding control acted: " + ", ".join(events))
    return out
