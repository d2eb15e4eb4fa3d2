"""report.html in a real browser (issue 16): headless Chromium (Debian's chromium + chromium-driver) via Selenium.

For the page of a run, a replay and a campaign, each written by its own command, the browser finds: no
console error, no network request other than the page itself and its data: images, every expected figure
(one <img> each, loaded: naturalWidth > 0), no src= or href= holding an http(s) URL (also checked on the
HTML source), and every summary number equal to the file it names (report.json, compare.json,
campaign.json), formatted as the page says it formats them. A screenshot of each page is saved.
`kfsitl report DIR` on a copy of the run gives the same numbers (and draws innovations.csv when present);
a bad DIR is one error line and exit 2. Without chromium / chromedriver the browser tests skip and say
what to install (.ci/run installs them).
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import kfsitl

ULOG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ulog"
REPLAY_LOG = ULOG / "sitl_6ba1abc7_with_groundtruth.ulg"        # ground truth with EKF2 beside it
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
INSTALL = "install Debian's chromium and chromium-driver (apt-get install -y chromium chromium-driver)"
RUN_FIGURES = ("attitude", "velocity", "position", "attitude-error", "position-error", "velocity-error", "nis",
               "timing", "latency")


# ---------------------------------------------------------------- the pages, made once per module
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("html-run")
    r = kfsitl("run", "--duration", "20", "--seed", "1", "--out", str(out), "--mavlink-out", "none", "--quiet")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def replay_dir(tmp_path_factory) -> Path:
    if not REPLAY_LOG.is_file():
        pytest.skip(f"shared PX4 log not present: {REPLAY_LOG}")
    out = tmp_path_factory.mktemp("html-replay")
    r = kfsitl("replay", str(REPLAY_LOG), "--to", "15", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def replay_set_dir(tmp_path_factory) -> Path:
    """``kfsitl replay --filter all`` of the log's first 15 s: every filter into OUT/<filter>/, OUT/compare.md and
    OUT/report.html. Its CPU cost (children's user + system time) is printed."""
    import resource

    if not REPLAY_LOG.is_file():
        pytest.skip(f"shared PX4 log not present: {REPLAY_LOG}")
    out = tmp_path_factory.mktemp("html-replay-set")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = kfsitl("replay", str(REPLAY_LOG), "--to", "15", "--filter", "all", "--out", str(out), "--quiet")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"replay --filter all --to 15: {after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime:.1f} "
          f"CPU s")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("html-campaign")
    r = kfsitl("campaign", "--scenarios", "cruise", "--filters", "eskf,mekf", "--seeds", "1-2", "--duration", "6",
               "--workers", "1", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    return out


# ---------------------------------------------------------------- the browser
@pytest.fixture(scope="module")
def browser():
    if not shutil.which("chromium") or not Path(CHROMEDRIVER).is_file():
        pytest.skip(f"headless Chromium not found (chromium: {shutil.which('chromium')}, {CHROMEDRIVER}): {INSTALL}")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed: pip install "
                                                                  "'selenium~=4.51.0'")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,2200"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    yield driver
    driver.quit()


# ---------------------------------------------------------------- independent readers of the page and the files
def fmt(v) -> str:
    """The page's documented number format (tools/html_cells.py): ints as they are, floats to 6 significant
    digits, None as n/a, booleans yes / no."""
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else "n/a"
    return str(v)


def at(doc, path: str):
    for part in path.split("."):
        doc = doc[int(part)] if isinstance(doc, list) else doc[part]
    return doc


class _Attrs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links, self.imgs, self.tags = [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        self.links += [(tag, k, v or "") for k, v in attrs if k in ("src", "href", "srcset", "action", "data")]
        if tag == "img":
            self.imgs.append(a)


def check_source(html: str) -> _Attrs:
    p = _Attrs()
    p.feed(html)
    bad = [x for x in p.links if re.match(r"\s*(https?:|//)", x[2], re.I)]
    assert not bad, bad[:3]
    assert "script" not in p.tags                      # an offline page of tables and images
    assert not re.search(r"https?://", html.replace("http://www.w3.org/2000/svg", "")), "a URL in the page text"
    return p


def load(browser, page: Path, shot: Path) -> dict:
    """Open ``page``, check what the browser saw, save a screenshot; return {figure id: naturalWidth}."""
    browser.get_log("browser")                                     # drop an earlier page's entries
    browser.get_log("performance")
    browser.get(page.resolve().as_uri())
    assert browser.execute_script("return document.readyState") == "complete"
    # one script call per question (not one WebDriver round trip per element)
    imgs = browser.execute_script("return Array.from(document.images).map(i => [i.dataset.figure, "
                                  "i.complete ? i.naturalWidth : 0, i.src.slice(0, 40)])")
    widths = {}
    for fig_id, width, src in imgs:
        assert src.startswith("data:image/png;base64,"), src
        widths[fig_id] = width
    refs = browser.execute_script("return Array.from(document.querySelectorAll('[src], [href]')).map(e => "
                                  "[e.tagName, e.getAttribute('src') || '', e.getAttribute('href') || ''])")
    for tag, src, href in refs:
        assert not re.match(r"\s*(https?:|//)", src) and not re.match(r"\s*(https?:|//)", href), (tag, src, href)
    severe = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not severe, severe
    urls = []
    for e in browser.get_log("performance"):
        msg = json.loads(e["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
    assert urls and all(u.startswith(("file:", "data:")) for u in urls), [u[:80] for u in urls]
    browser.save_screenshot(str(shot))
    print(f"screenshot: {shot}")
    assert shot.stat().st_size > 10_000
    return widths


def shown(browser) -> dict:
    """{data-path: the cell's text as displayed} of the open page."""
    pairs = browser.execute_script("return Array.from(document.querySelectorAll('[data-path]')).map(e => "
                                   "[e.dataset.path, e.innerText.trim()])")
    out = dict(pairs)
    assert len(out) == len(pairs), "a data-path shown twice"
    return out


def table_rows(browser, table_id: str) -> list:
    """The displayed cell texts of each data row of the table in element ``table_id``."""
    return browser.execute_script(
        "return Array.from(document.querySelectorAll('#' + arguments[0] + ' tr')).slice(1).map(r => "
        "Array.from(r.querySelectorAll('td')).map(c => c.innerText.trim()))", table_id)


def check_numbers(browser, doc: dict, must: tuple[str, ...]) -> int:
    """Every [data-path] cell shows the file's value at that path; ``must`` paths are among them."""
    seen = shown(browser)
    for path, txt in seen.items():
        assert txt == fmt(at(doc, path)), (path, txt, at(doc, path))
    missing = [m for m in must if m not in seen]
    assert not missing, missing
    return len(seen)


def check_verdicts(browser, table_id: str, value_col: int, lower_col: int, upper_col: int) -> int:
    """Each row's verdict (last cell) says where its value lies against its bounds (as shown)."""
    n = 0
    for cells in table_rows(browser, table_id):
        v, lo, hi = float(cells[value_col]), float(cells[lower_col]), float(cells[upper_col])
        want = "inside" if lo <= v <= hi else ("below the bounds" if v < lo else "above the bounds")
        assert cells[-1] == want, cells
        n += 1
    return n


def figures_expected(d: Path, base: tuple) -> set:
    ids = {f"fig-{n}" for n in base}
    if (d / "nees.csv").is_file():
        ids.add("fig-nees")
    if (d / "innovations.csv").is_file():
        with open(d / "innovations.csv") as f:
            ids |= {f"fig-innov-{r['kind']}" for r in csv.DictReader(f)}
    return ids


# ---------------------------------------------------------------- run
def test_run_page_in_a_browser(browser, run_dir, tmp_path):
    page = run_dir / "report.html"
    rep = json.loads((run_dir / "report.json").read_text())
    src = check_source(page.read_text())
    assert (run_dir / "nees.csv").is_file() and (run_dir / "timing.json").is_file()     # an ESKF run writes both
    want = figures_expected(run_dir, RUN_FIGURES)
    assert len(want) >= 6
    widths = load(browser, page, tmp_path / "run.png")
    assert set(widths) == want and len(src.imgs) == len(want), (sorted(widths), sorted(want))
    assert all(w and w > 0 for w in widths.values()), widths
    n = check_numbers(browser, rep, ("attitude_rmse_deg.roll", "attitude_rmse_deg.pitch", "attitude_rmse_deg.yaw",
                                     "position_rmse_m.horizontal", "velocity_rmse_mps.north", "realtime_factor",
                                     "nees.9dof.mean", "nis.gnss_pos.mean", "nis.mag.upper",
                                     "health.transitions.0.t_us", "timing_us.estimator.p99",
                                     "links.can_bus.bus.load_percent"))
    assert n > 60
    assert check_verdicts(browser, "summary-nis", 1, 2, 3) == len(rep["nis"])
    assert check_verdicts(browser, "summary-nees", 1, 4, 5) == len(rep["nees"])
    # the page's own data files agree with report.json: every task run is in its histogram, and the NEES
    # series' mean after convergence is report.json's mean NEES
    timing = json.loads((run_dir / "timing.json").read_text())
    for task, h in timing["tasks"].items():
        assert sum(h["counts"]) == rep["timing_us"][task]["runs"], task
        assert len(h["edges_us"]) == len(h["counts"]) + 1 and h["edges_us"] == sorted(h["edges_us"])
    nees = np.genfromtxt(run_dir / "nees.csv", delimiter=",", names=True)
    after = nees["t_us"] >= rep["convergence_s"] * 1e6
    for subset, v in rep["nees"].items():
        assert np.mean(nees[f"nees_{subset}"][after]) == pytest.approx(v["mean"], rel=1e-7)
        assert int(after.sum()) == v["epochs"]
    # the NEES bounds the page computes are the χ² quantiles of the mean over the epochs
    from scipy.stats import chi2

    cells = table_rows(browser, "summary-nees")[0]
    dof, ep = rep["nees"][cells[0]]["dof"], rep["nees"][cells[0]]["epochs"]
    assert cells[4] == fmt(float(chi2.ppf(0.025, dof * ep) / ep))
    assert cells[5] == fmt(float(chi2.ppf(0.975, dof * ep) / ep))


def write_innovations_fixture(d: Path, rep: dict, seed: int = 7) -> int:
    """TEST FIXTURE, not the firmware's log: an innovations.csv in the innovation log's contract (header, kinds,
    fused/reason, per-axis cells empty beyond dim) with one row per fusion attempt of report.json's counts,
    spread over the run after alignment. Innovations are N(0, var); test ratio = NIS / 5² (gate 5σ)."""
    from estimator.core.status import MEAS_DIM

    rng = np.random.default_rng(seed)
    rows = []
    t0, t1 = 1_000_000, int(rep["duration_s"] * 1e6)
    for kind, rec in rep["fusion"].items():
        n_f, n_r = int(rec["fused"]), int(rec["rejected"]) + int(rec.get("nonfinite", 0))
        dim = MEAS_DIM[kind]
        var = {"gnss_pos": 1.0, "gnss_vel": 0.01, "baro": 0.04, "mag": 2.5e-5}.get(kind, 1e-2)
        fused = np.r_[np.ones(n_f, bool), np.zeros(n_r, bool)]
        rng.shuffle(fused)
        for t, ok in zip(np.linspace(t0, t1, fused.size).astype(np.int64), fused, strict=True):
            y = rng.normal(0.0, math.sqrt(var), dim) * (1.0 if ok else 8.0)
            nis = float(np.sum(y * y) / var)
            cells = [f"{v:.6g}" for v in y] + [""] * (3 - dim) + [f"{var:.6g}"] * dim + [""] * (3 - dim)
            rows.append([str(int(t)), kind, "1" if ok else "0", "" if ok else "gate", f"{nis / 25.0:.6g}",
                         f"{nis:.6g}", str(dim), *cells])
    rows.sort(key=lambda r: int(r[0]))
    head = "t_us,kind,fused,reason,test_ratio,nis,dim,innov_0,innov_1,innov_2,innov_var_0,innov_var_1,innov_var_2"
    (d / "innovations.csv").write_text(head + "\n" + "\n".join(",".join(r) for r in rows) + "\n")
    return len(rows)


def test_kfsitl_report_on_a_copied_run_gives_the_same_numbers(browser, run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    (copy / "report.html").unlink()
    rep = json.loads((copy / "report.json").read_text())
    if not (run_dir / "innovations.csv").is_file():         # before the innovation log: the contract's fixture
        n = write_innovations_fixture(copy, rep)
        assert n == sum(v["fused"] + v["rejected"] + v.get("nonfinite", 0) for v in rep["fusion"].values())
    r = kfsitl("report", str(copy))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"kfsitl report: run page {copy / 'report.html'}")
    cells = {}
    for d, name in ((run_dir, "orig"), (copy, "copy")):
        load(browser, d / "report.html", tmp_path / f"{name}.png")
        cells[name] = shown(browser)
    assert cells["orig"] == cells["copy"] and len(cells["copy"]) > 60
    want = figures_expected(copy, RUN_FIGURES)
    assert {f"fig-innov-{k}" for k in rep["fusion"]} <= want
    widths = load(browser, copy / "report.html", tmp_path / "copy-innov.png")
    assert set(widths) == want and all(w > 0 for w in widths.values())
    assert "innovations.csv is not in this directory" not in (copy / "report.html").read_text()


# ---------------------------------------------------------------- replay
def test_replay_page_in_a_browser_overlays_ekf2(browser, replay_dir, tmp_path):
    page = replay_dir / "report.html"
    c = json.loads((replay_dir / "compare.json").read_text())
    assert c["reference"] == "groundtruth" and (replay_dir / "ekf2.csv").is_file()
    check_source(page.read_text())
    base = ("attitude", "velocity", "position", "attitude-error", "position-error", "velocity-error", "nis",
            "innovation-rms")
    want = figures_expected(replay_dir, base)
    widths = load(browser, page, tmp_path / "replay.png")
    assert set(widths) == want and all(w > 0 for w in widths.values()), (sorted(widths), sorted(want))
    check_numbers(browser, c, ("roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg", "samples",
                               "ekf2_vs_reference.roll_rms_deg", "ekf2_vs_reference.yaw_rms_deg",
                               "sensors.gnss_vel.nis_mean", "speed.x_log_time"))
    assert check_verdicts(browser, "summary-nis", 1, 2, 3) == len(c["sensors"])
    # the EKF2 overlay is the log's own estimate: its file holds finite attitude on most scored rows
    e = np.genfromtxt(replay_dir / "ekf2.csv", delimiter=",", names=True)
    assert np.isfinite(e["roll_deg"]).mean() > 0.9


# ---------------------------------------------------------------- replay --filter all
SET_FIGURES = {"fig-attitude-error", "fig-position-error", "fig-rms", "fig-nis-set"}
SET_SCORES = ("roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg", "position_horizontal_rms_m", "samples")


def shown_in_files(browser) -> dict:
    """{(data-file, data-path): the cell's text} of the open page (a replay set: one compare.json per filter)."""
    cells = browser.execute_script("return Array.from(document.querySelectorAll('[data-path]')).map(e => "
                                   "[e.dataset.file || '', e.dataset.path, e.innerText.trim()])")
    return {(f, p): t for f, p, t in cells}


def set_filters() -> list:
    """The filters `replay --filter all` replays: every name but the aliases (ukfm runs ukf)."""
    from firmware_sim.estimator_task import FILTER_ALIASES, FILTERS

    return sorted(set(FILTERS) - set(FILTER_ALIASES))


def test_replay_set_page_in_a_browser(browser, replay_set_dir, tmp_path):
    d = replay_set_dir
    filters = set_filters()
    docs = {f: json.loads((d / f / "compare.json").read_text()) for f in filters}
    page = d / "report.html"
    assert page.is_file(), "replay --filter all wrote no OUT/report.html"
    src = check_source(page.read_text())
    widths = load(browser, page, tmp_path / "replay-set.png")
    assert set(widths) == SET_FIGURES and len(src.imgs) == len(SET_FIGURES), sorted(widths)
    assert all(w and w > 0 for w in widths.values()), widths
    assert browser.execute_script("return document.body.dataset.kind") == "replay-set"
    # every number is its file's value at its path; the file is one of the filters' compare.json
    cells = shown_in_files(browser)
    for (file, path), txt in cells.items():
        assert file in {f"{f}/compare.json" for f in filters}, file
        assert txt == fmt(at(docs[file.split("/")[0]], path)), (file, path, txt)
    for f, c in docs.items():
        want = [*(k for k in SET_SCORES if k in c), *(f"sensors.{s}.nis_mean" for s in c["sensors"])]
        assert not [p for p in want if (f"{f}/compare.json", p) not in cells], f
    assert "ekf2_vs_reference" in docs["eskf"]              # ground truth with EKF2 beside it: EKF2's row once
    ekf2 = [k for k in cells if k[1].startswith("ekf2_vs_reference.")]
    assert sorted(p for _, p in ekf2) == sorted(f"ekf2_vs_reference.{k}" for k in SET_SCORES)
    # the side-by-side table: one row per filter then EKF2; its verdicts are those of compare.json's bounds
    rows = table_rows(browser, "summary-set")
    assert [r[0] for r in rows] == filters + ["EKF2 (onboard)"]
    assert rows[filters.index("mekf")][2 + SET_SCORES.index("position_horizontal_rms_m")] == "n/a"   # no position
    head = browser.execute_script("return Array.from(document.querySelectorAll('#summary-set th')).map(h => "
                                  "h.innerText.trim())")
    for r in rows[:-1]:
        for s, v in docs[r[0]]["sensors"].items():
            lo, hi = v["nis_bounds_95"]
            want = "inside" if lo <= v["nis_mean"] <= hi else ("below the bounds" if v["nis_mean"] < lo
                                                                  else "above the bounds")
            assert r[head.index(f"{s} verdict")] == want, (r[0], s)
    assert check_verdicts(browser, "summary-nis", 2, 3, 4) == sum(len(c["sensors"]) for c in docs.values())
    # compare.md (3 decimals) says the same as the page
    md = {ln.split("|")[1].strip(): ln.split("|")[3:8] for ln in (d / "compare.md").read_text().splitlines()
          if ln.startswith("| ") and not ln.startswith("| filter")}
    for f, c in docs.items():
        for cell, key in zip(md[f], SET_SCORES, strict=True):
            if c.get(key) is None:                            # a filter without position (the MEKF AHRS)
                assert cell.strip() == "–", (f, key)
            else:
                assert float(cell) == pytest.approx(c[key], abs=6e-4), (f, key)
    # one relative link per filter, each to that filter's own page, which exists
    links = browser.execute_script("return Array.from(document.querySelectorAll('a[href]')).map(a => "
                                   "[a.getAttribute('href'), a.innerText.trim()])")
    pages = [(h, t) for h, t in links if not h.startswith("#")]
    assert sorted(pages) == sorted((f"{f}/report.html", f) for f in filters), pages
    for h, _ in pages:
        assert (d / h).resolve().is_file() and (d / h).resolve().parent.parent == d.resolve(), h


def test_kfsitl_report_on_a_copied_replay_set_gives_the_same_numbers(browser, replay_set_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(replay_set_dir, copy)
    (copy / "report.html").unlink(missing_ok=True)
    r = kfsitl("report", str(copy))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"kfsitl report: replay-set page {copy / 'report.html'}")
    cells = {}
    for d, name in ((replay_set_dir, "orig"), (copy, "copy")):
        widths = load(browser, d / "report.html", tmp_path / f"set-{name}.png")
        assert set(widths) == SET_FIGURES and all(w > 0 for w in widths.values())
        cells[name] = shown_in_files(browser)
    assert cells["orig"] == cells["copy"]
    assert len(cells["copy"]) >= len(set_filters()) * (len(SET_SCORES) + 1) + len(SET_SCORES)


def test_replay_set_dir_without_a_filter_is_one_error_line(tmp_path, capsys):
    (tmp_path / "compare.md").write_text("| filter | reference |\n|---|---|\n| eskf | groundtruth |\n")
    assert "looks like a replay set (compare.md) but has no <filter>/compare.json" in _report_in_process(capsys,
                                                                                                      tmp_path)
    (tmp_path / "eskf").mkdir()
    (tmp_path / "eskf" / "compare.json").write_text("{}")
    assert "of the replay set has no estimate.csv, reference.csv" in _report_in_process(capsys, tmp_path)


# ---------------------------------------------------------------- campaign
def test_campaign_page_in_a_browser(browser, campaign_dir, tmp_path):
    page = campaign_dir / "report.html"
    doc = json.loads((campaign_dir / "campaign.json").read_text())
    assert doc["ok"] == 4
    check_source(page.read_text())
    want = {f"fig-{n}" for n in ("anees-cruise", "envelope-cruise", "rmse-box", "anees-groups", "nis-groups", "cost",
                                 "rmse-seeds")}
    widths = load(browser, page, tmp_path / "campaign.png")
    assert set(widths) == want and all(w > 0 for w in widths.values()), sorted(widths)
    must = tuple(f"groups.{i}.rmse.{m}.median" for i in range(len(doc["groups"])) for m in ("roll", "horizontal"))
    check_numbers(browser, doc, must + ("runs", "ok", "groups.0.anees.9dof.value", "groups.0.nis.mag.mean"))
    assert check_verdicts(browser, "summary-anees", 5, 6, 7) == sum(len(g["anees"]) for g in doc["groups"])
    # `kfsitl report` on the campaign folder (in process: the same code as the command) writes the same page
    from tools.cli import main

    before = page.read_text()
    page.unlink()
    assert main(["report", str(campaign_dir), "--quiet"]) == 0
    assert page.read_text() == before


# ---------------------------------------------------------------- bad DIR
def _one_error(r) -> str:
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kfsitl: error: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def _report_in_process(capsys, d: Path) -> str:
    """``kfsitl report D`` through the CLI's main (as the command line, without a new interpreter each time)."""
    from types import SimpleNamespace

    from tools.cli import main

    rc = main(["report", str(d)])
    out = capsys.readouterr()
    return _one_error(SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err))


def test_bad_dir_is_one_error_line_and_exit_2(tmp_path, capsys):
    assert "no such directory" in _one_error(kfsitl("report", str(tmp_path / "nowhere")))     # the real command
    (tmp_path / "f").write_text("x")
    assert "not a directory" in _report_in_process(capsys, tmp_path / "f")
    assert "not a kfsitl run, replay or campaign directory" in _report_in_process(capsys, tmp_path)
    d = tmp_path / "run"
    d.mkdir()
    (d / "report.json").write_text("{not json")
    assert "has no estimate.csv, truth.csv" in _report_in_process(capsys, d)
    for name in ("estimate.csv", "truth.csv"):
        (d / name).write_text("t_us,roll_deg\n0,1\n")
    assert "is not valid JSON" in _report_in_process(capsys, d)
    (d / "report.json").write_text("[1, 2]")
    assert "expected a JSON object" in _report_in_process(capsys, d)
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "campaign.json").write_text("{}")
    assert "has no runs.parquet" in _report_in_process(capsys, tmp_path / "c")


def test_unreadable_csv_is_one_error_line(run_dir, tmp_path, capsys):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    (d / "truth.csv").write_text("roll_deg\n1\n")
    assert "truth.csv: no column 't_us'" in _report_in_process(capsys, d)
    shutil.copy(run_dir / "truth.csv", d / "truth.csv")
    (d / "innovations.csv").write_text("t_us,kind\n1,baro\n")
    assert "innovations.csv: no column 'fused'" in _report_in_process(capsys, d)
    (d / "innovations.csv").write_text("t_us,kind,reason,fused,test_ratio,dim\n1,baro,,yes,0.1,1\n")
    assert "column 'fused' is not numeric" in _report_in_process(capsys, d)
