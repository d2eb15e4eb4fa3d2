"""``kfsitl campaign compare A/ B/``: which metrics moved beyond their run-to-run spread.

Runs of the two campaigns are paired by (scenario, filter, dtype, overrides, seed). A group (scenario,
filter, dtype) that has one override setting on each side is paired across them even when the settings
differ (A the nominal firmware, B a mistuned one), and the output says so. For each group and metric
(the RMSEs of campaign.json, the mean NEES per subset, the mean NIS per sensor) the paired differences
B − A go through a Wilcoxon signed-rank test (``scipy.stats.wilcoxon``, two-sided); a metric whose p-value
is below ``alpha`` is flagged as moved, with the direction of its median change. Identical values on
every seed (a rerun of the same code) is "no change" without a test. With n pairs the test's smallest
two-sided p-value is 2 / 2^n (every difference of one sign): when that is not below ``alpha`` the output
says "too few pairs" (``alpha`` 0.01 needs 8 seeds, 0.05 needs 6).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from links.atomic_file import write_text as atomic_text
from tools.cli_common import UsageError


def min_pairs(alpha: float) -> int:
    """The fewest pairs whose exact signed-rank test can give p < alpha (smallest p: 2 / 2^n)."""
    n = 1
    while 2.0 ** (1 - n) >= alpha:
        n += 1
    return n


def _metrics(row: dict) -> dict:
    from tools.campaign_summary import RMSE, rmse_value

    out = {f"rmse.{m}": rmse_value(row, m) for m in RMSE}
    for k, v in row.items():
        if (k.startswith("nees.") and k.endswith(".mean")) or (k.startswith("nis.") and k.endswith(".mean")):
            out[k] = v
    return out


def _load(folder: str) -> list[dict]:
    from tools.campaign_store import read_parquet

    p = Path(folder) / "runs.parquet"
    if not p.is_file():
        raise UsageError(f"campaign compare: {folder!r} has no runs.parquet (not a campaign's out folder)")
    try:
        return [r for r in read_parquet(p) if r.get("ok")]
    except Exception as e:        # pyarrow raises several types on a damaged file
        raise UsageError(f"campaign compare: cannot read {p} ({type(e).__name__})") from None


def _pair(a_rows: list[dict], b_rows: list[dict]) -> dict:
    """``{(scenario, filter, dtype, "A-overrides → B-overrides"): [(a_row, b_row), ...]}`` by seed."""
    def by_group(rows):
        g: dict = {}
        for r in rows:
            g.setdefault((r["scenario"], r["filter"], r["dtype"]), {}).setdefault(r["overrides"], {})[r["seed"]] = r
        return g

    ga, gb = by_group(a_rows), by_group(b_rows)
    out = {}
    for key in ga.keys() & gb.keys():
        oa, ob = ga[key], gb[key]
        if len(oa) == 1 and len(ob) == 1:
            combos = [(next(iter(oa)), next(iter(ob)))]
        else:
            combos = [(o, o) for o in oa.keys() & ob.keys()]
        for a_ov, b_ov in combos:
            seeds = sorted(oa[a_ov].keys() & ob[b_ov].keys())
            label = a_ov if a_ov == b_ov else f"{a_ov} → {b_ov}"
            out[(*key, label)] = [(oa[a_ov][s], ob[b_ov][s]) for s in seeds]
    return dict(sorted(out.items()))


def compare_metric(a: list, b: list, alpha: float) -> dict:
    """The test of one metric over paired values (None pairs left out)."""
    from scipy.stats import wilcoxon

    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x is not None and y is not None]
    n = len(pairs)
    res = {"pairs": n, "median_a": None, "median_b": None, "median_change": None, "p": None, "moved": False}
    if not n:
        res["verdict"] = "no data"
        return res
    x, y = np.array(pairs, float).T
    d = y - x
    res.update(median_a=float(np.median(x)), median_b=float(np.median(y)), median_change=float(np.median(d)))
    if np.all(d == 0):
        res.update(p=1.0, verdict="identical")
        return res
    if n < min_pairs(alpha):
        res["verdict"] = "too few pairs"
        return res
    p = float(wilcoxon(y, x, zero_method="wilcox", alternative="two-sided").pvalue)
    moved = p < alpha
    res.update(p=p, moved=moved, verdict=("worse" if np.median(d) > 0 else "better") if moved else "within spread")
    return res


def compare(a_dir: str, b_dir: str, alpha: float = 0.01) -> dict:
    """``{"alpha", "groups": [{scenario, filter, dtype, overrides, pairs, metrics: {name: test}}], "moved": [...]}``.

    Every metric here is an error or a consistency figure: larger is worse for RMSE; for NEES and NIS
    "worse"/"better" only says up/down (see their χ² bounds in campaign.json).
    """
    pairs = _pair(_load(a_dir), _load(b_dir))
    if not pairs:
        raise UsageError(f"campaign compare: {a_dir} and {b_dir} share no (scenario, filter, dtype) with "
                         f"common seeds")
    groups, moved = [], []
    for (sc, f, dt, ov), prs in pairs.items():
        names = sorted({k for a, b in prs for k in (*_metrics(a), *_metrics(b))})
        tests = {m: compare_metric([_metrics(a).get(m) for a, _ in prs], [_metrics(b).get(m) for _, b in prs], alpha)
                 for m in names}
        groups.append({"scenario": sc, "filter": f, "dtype": dt, "overrides": ov, "pairs": len(prs), "metrics": tests})
        moved += [{"scenario": sc, "filter": f, "dtype": dt, "overrides": ov, "metric": m, **t}
                  for m, t in tests.items() if t["moved"]]
    return {"a": str(a_dir), "b": str(b_dir), "alpha": alpha, "groups": groups, "moved": moved}


def cmd_compare(args) -> int:
    if len(args.target) != 3:
        raise UsageError("campaign compare: expected two campaign folders: kfsitl campaign compare A/ B/")
    doc = compare(args.target[1], args.target[2], args.alpha)
    if args.json:
        atomic_text(args.json, json.dumps(doc, indent=1) + "\n")
    if args.quiet:
        return 0
    print(f"kfsitl campaign compare: A = {doc['a']}, B = {doc['b']} (Wilcoxon signed-rank on paired seeds, "
          f"alpha {doc['alpha']:g})")
    for g in doc["groups"]:
        moved = [(m, t) for m, t in g["metrics"].items() if t["moved"]]
        print(f"  {g['scenario']} {g['filter']} {g['dtype']} {g['overrides']}: {g['pairs']} pairs, "
              f"{len(moved)} of {len(g['metrics'])} metrics moved")
        for m, t in moved:
            print(f"    {t['verdict']:6s} {m}: median {t['median_a']:.4g} → {t['median_b']:.4g} "
                  f"(change {t['median_change']:+.3g}, p = {t['p']:.2g})")
        few = [m for m, t in g["metrics"].items() if t["verdict"] == "too few pairs"]
        if few:
            print(f"    {len(few)} metrics differ but {g['pairs']} pairs are too few for the test "
                  f"(need ≥ {min_pairs(doc['alpha'])})")
    print(f"  {len(doc['moved'])} metrics moved beyond their run-to-run spread" if doc["moved"]
          else "  no metric moved beyond its run-to-run spread")
    return 0
