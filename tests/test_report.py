"""Tests of the report (asabench.report) on a synthetic registry with known numbers.

The registry is written through the real Registry API (claim_run/complete_run, add_curve,
put_evaluation) once per module; the report is built once and inspected by the tests.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from asabench.registry import Registry, make_run_id

PEND, CHEE = "PendulumSwingup", "CheetahRun"
SEEDS = (0, 1, 2)
BASE = {"ppo": 800.0, "na": 700.0, "nr": 780.0, "atla": 760.0, "nhybrid": 820.0, "asa": 850.0}
RESIST = {"ppo": 0.0, "na": 0.2, "nr": 0.5, "atla": 0.5, "nhybrid": 0.7, "asa": 0.9}
SEVERITY = {"none": 0.0, "random-hybrid": 40.0, "action": 60.0, "obs": 90.0, "naive-hybrid": 150.0,
            "hybrid": 200.0, "co-trained": 80.0, "mad": 100.0, "critic-hybrid": 120.0}
# Table 2, PPO, PendulumSwingup: seed -> (mean, std). The median seed is seed 2 (mean 500).
PPO_CLEAN = {0: (900.0, 5.0), 1: (100.0, 5.0), 2: (500.0, 20.0)}


def mean_std(task, method, seed, attack="none", eta=0.0, kappa=0.0, mass=1.0, damping=1.0):
    if (task, method, attack, mass, damping) == (PEND, "ppo", "none", 1.0, 1.0):
        return PPO_CLEAN[seed]
    b = max(eta, kappa) / 0.05
    m = BASE[method] - SEVERITY[attack] * (1.0 - RESIST[method]) * b
    m -= 300.0 * (abs(mass - 1.0) + abs(damping - 1.0)) * (1.5 - RESIST[method])
    return float(np.clip(m + 10.0 * (seed - 1), 0.0, 1000.0)), 10.0 + 2.0 * seed


def returns(mean, std, n=20):
    return [mean - std, mean + std] * (n // 2)  # population std is exactly `std`


def _train(reg, task, method, eta, kappa, seed, **config):
    cfg = {"env": task, "method": method, "eta": eta, "kappa": kappa, "seed": seed, "num_timesteps": 4000, **config}
    rid = make_run_id("train", cfg, seed)
    reg.claim_run(rid, kind="train", task=task, method=method, eta=eta, kappa=kappa, seed=seed, config=cfg,
                  code_version="test-abc", packages={"jax": "x"}, device="cpu:test", num_timesteps=4000)
    reg.complete_run(rid, 4000)
    return rid


def _attacker(reg, victim, method, eta, kappa, seed, tag, complete=True):
    cfg = {"env": PEND, "method": method, "eta": eta, "kappa": kappa, "victim": victim, "tag": tag}
    rid = make_run_id("attack", cfg, seed)
    reg.claim_run(rid, kind="attack", task=PEND, method=method, eta=eta, kappa=kappa, seed=seed, config=cfg,
                  code_version="test-abc", packages={}, device="cpu:test", num_timesteps=1000, parent=victim)
    if complete:
        reg.complete_run(rid, 1000)
    else:
        reg.fail_run(rid, "synthetic failure")
    return rid


def _eval(reg, rid, task, method, seed, attack, eta=0.0, kappa=0.0, mass=1.0, damping=1.0, attacker=None,
          value=None):
    m, s = value or mean_std(task, method, seed, attack, eta, kappa, mass, damping)
    reg.put_evaluation(dict(run_id=rid, attack=attack, eta=eta, kappa=kappa, attacker=attacker, mass_scale=mass,
                            damping_scale=damping, episodes=20, deterministic=True, backend="mjx",
                            returns=returns(m, s), code_version="test-abc", device="cpu:test"))


@pytest.fixture
def errorbars(monkeypatch):
    """Every error bar drawn while the test runs: [(axes, y, (down, up))]."""
    from matplotlib.axes import Axes

    drawn, errorbar = [], Axes.errorbar

    def record(self, x, y, yerr=None, **kw):
        drawn.append((self, np.asarray(y, float), np.asarray(yerr, float)))
        return errorbar(self, x, y, yerr=yerr, **kw)

    monkeypatch.setattr(Axes, "errorbar", record)
    return drawn


def _train_budgets(method, budgets):
    return {"ppo": [(0.0, 0.0)], "nr": [(b, 0.0) for b in budgets], "atla": [(0.0, b) for b in budgets]}.get(
        method, [(budgets[0], budgets[0])])


def make_registry(root: Path) -> Registry:
    reg = Registry(root)
    budgets = (0.05, 0.10)
    for method in BASE:
        for eta, kappa in _train_budgets(method, budgets):
            at_tb = (eta, kappa) in [(0.0, 0.0), (0.05, 0.0), (0.0, 0.05), (0.05, 0.05)]
            for seed in SEEDS:
                rid = _train(reg, PEND, method, eta, kappa, seed)
                steps = [0, 1000, 2000, 3000, 4000]
                vals = [(BASE[method] - 200 * max(eta, kappa)) * (1 - np.exp(-st / 1500)) + 5 * seed for st in steps]
                reg.add_curve(rid, "train" if method == "nhybrid" else "eval", list(zip(steps, vals)))
                ev = lambda *a, **k: _eval(reg, rid, PEND, method, seed, *a, **k)  # noqa: E731
                ev("none")
                if not at_tb:
                    ev("co-trained", *((0.05, 0.0) if method == "nr" else (0.0, 0.05)))
                    continue
                for scale in (0.5, 1.5):
                    ev("none", mass=scale)
                    ev("none", damping=scale)
                for attack in ("naive-hybrid", "hybrid"):
                    if method != "ppo":
                        ev(attack, 0.05, 0.05)
                if method in ("nhybrid", "asa"):
                    ev("action", 0.05, 0.0)
                    ev("obs", 0.0, 0.05)
                if method in ("nr", "atla"):
                    for b in budgets:
                        same, cross = ((b, 0.0), (0.0, b)) if method == "nr" else ((0.0, b), (b, 0.0))
                        ev("co-trained", *same)
                        ev("obs" if method == "nr" else "action", *cross)
                if method == "ppo":
                    for b in budgets:
                        for attack, eb in (("random-hybrid", (b, b)), ("action", (b, 0.0)), ("obs", (0.0, b)),
                                           ("naive-hybrid", (b, b)), ("mad", (0.0, b)), ("critic-hybrid", (b, b))):
                            ev(attack, *eb)
                        if b != 0.05:
                            ev("hybrid", b, b)
                    a1 = _attacker(reg, rid, "asa", 0.05, 0.05, seed, "a1")
                    ev("hybrid", 0.05, 0.05, attacker=a1)
                    if seed == 1:  # a second, stronger attacker for seed 1, and a failed one
                        a2 = _attacker(reg, rid, "asa", 0.05, 0.05, seed, "a2")
                        ev("hybrid", 0.05, 0.05, attacker=a2, value=(123.0, 7.0))
                        a3 = _attacker(reg, rid, "asa", 0.05, 0.05, seed, "a3", complete=False)
                        ev("hybrid", 0.05, 0.05, attacker=a3, value=(1.0, 1.0))
    for method in ("ppo", "nr", "asa"):  # CheetahRun: a few methods, clean and hybrid only, no curves
        eta, kappa = {"ppo": (0.0, 0.0), "nr": (0.1, 0.0), "asa": (0.1, 0.1)}[method]
        for seed in SEEDS:
            rid = _train(reg, CHEE, method, eta, kappa, seed)
            _eval(reg, rid, CHEE, method, seed, "none")
            _eval(reg, rid, CHEE, method, seed, "hybrid", 0.1, 0.1)
    return reg


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from asabench.report import build_report

    root = tmp_path_factory.mktemp("registry") / "results"
    make_registry(root)
    out = tmp_path_factory.mktemp("report") / "report"
    manifest = build_report(root, out, suite_name="suites/synthetic.toml", suite_description="synthetic, not a result")
    return root, out, manifest


def _row(md: str, start: str) -> str:
    rows = [ln for ln in md.splitlines() if ln.startswith(f"| {start} ")]
    assert len(rows) == 1, (start, md)
    return rows[0]


def test_median_seed_protocol_and_paper_values(built):
    _, out, _ = built
    md = (out / "table2.md").read_text()
    row = _row(md, "PPO")
    # seeds 0, 1, 2 have means 900, 100, 500 -> the 500 seed, its own std (20), 3 seeds; the paper beside it
    assert "500.0 ± 20.0 (n=3)" in row
    assert "932.5 ± 41.6" in row  # published PPO / PendulumSwingup
    assert "919.2 ± 2.6" in row  # published PPO / CheetahRun, our CheetahRun cell next to it
    csv = pd.read_csv(out / "table2.csv")
    cell = csv[(csv.method == "ppo") & (csv.task == PEND)].iloc[0]
    assert (cell["mean"], cell["std"], cell["median_seed"], cell["n_seeds"]) == (500.0, 20.0, 2, 3)
    assert cell["paper_mean"] == 932.5 and cell["delta"] == pytest.approx(500.0 - 932.5)
    asa = csv[(csv.method == "asa") & (csv.task == PEND)].iloc[0]
    assert asa["mean"] == pytest.approx(850.0) and asa["median_seed"] == 1


def test_missing_cells_are_dashes_never_zero(built):
    _, out, manifest = built
    md = (out / "table3.md").read_text()
    row = _row(md, "NA-PPO")
    cells = [c.strip() for c in row.strip("|").split("|")]
    # columns: Method, Pendulum ours, Pendulum paper, Cheetah ours, Cheetah paper (FingerSpin absent)
    assert cells[3] == "—" and cells[4] == "731.4 ± 27.4"
    assert "0.0 ± 0.0" not in md
    t5 = pd.read_csv(out / "table5.csv")
    gone = t5[(t5.task == CHEE)]
    assert gone["mean"].isna().all() and (gone["ours"] == "—").all()
    assert any("table 3: NA-PPO / CheetahRun" in m for m in manifest["missing"])
    tex = (out / "table3.tex").read_text()
    assert "---" in tex and r"$\pm$" in tex
    assert "PPO$^\\dagger$" in tex  # beyond-paper row marked


def test_strongest_completed_attacker_is_used(built):
    _, out, _ = built
    t4 = pd.read_csv(out / "table4.csv")
    ppo = t4[(t4.method == "ppo") & (t4.task == PEND)].iloc[0]
    assert bool(ppo["beyond_paper"]) and np.isnan(ppo["paper_mean"])
    cells = pd.read_csv(out / "cells.csv")
    c = cells[(cells.task == PEND) & (cells.method == "ppo") & (cells.attack == "hybrid") & (cells.eta == 0.05)]
    assert len(c) == 1
    # seed means: 0 -> 800-200-10=590, 1 -> 123 (stronger attacker; the failed one's 1.0 is ignored), 2 -> 610
    assert c.iloc[0]["mean"] == pytest.approx(590.0) and c.iloc[0]["seed"] == 0
    assert ppo["mean"] == pytest.approx(590.0)


def test_every_file_exists_and_pngs_are_readable(built):
    import matplotlib.image as mpimg

    _, out, manifest = built
    for n in (2, 3, 4, 5):
        for ext in ("md", "tex", "csv"):
            assert (out / f"table{n}.{ext}").is_file()
    for name in ("stats.md", "index.md", "index.html", "manifest.json", "cells.csv"):
        assert (out / name).is_file(), name
    expected = {f"fig{k}_{t}.png" for k in (3, 4, 5, 6, 7, 8) for t in (PEND, CHEE)}
    assert {Path(p).name for p in manifest["figures"]} == expected
    for p in manifest["figures"]:
        img = mpimg.imread(p)
        assert img.ndim == 3 and min(img.shape[:2]) > 100
        assert float(np.std(img[..., :3])) > 0.02, f"{p} looks blank"
    empty = {Path(p).name for p in manifest["empty_figures"]}
    # CheetahRun has no curves, no nr/atla budget grids and no model changes (but a PPO hybrid point: fig 6)
    assert empty == {f"fig{k}_{CHEE}.png" for k in (3, 4, 5, 7, 8)}
    rel = json.loads((out / "manifest.json").read_text())
    assert all((out / p).is_file() for p in rel["figures"] + rel["tables"])


def test_statistics(built):
    _, out, _ = built
    iqm = pd.read_csv(out / "stats_iqm.csv")
    clean = iqm[(iqm.scope == PEND) & (iqm.method == "asa") & (iqm.attack == "none")].iloc[0]
    assert clean["iqm"] == pytest.approx(850.0) and clean["lo"] <= 850.0 <= clean["hi"]
    assert (iqm.scope.str.startswith("all tasks")).any()
    poi = pd.read_csv(out / "stats_poi.csv")
    nr = poi[(poi.scope == PEND) & (poi.baseline == "nr")].iloc[0]
    # attacks evaluated for both ASA-PPO and NR-PPO (clean and co-trained excluded); ASA's worst case wins
    assert nr["poi"] == 1.0 and nr["attacks"].split(",") == ["obs", "naive-hybrid", "hybrid"]
    worst = pd.read_csv(out / "stats_worst.csv")
    ppo = worst[(worst.scope == PEND) & (worst.method == "ppo")].iloc[0]
    assert ppo["worst_attack"] == "hybrid" and ppo["n_attacks"] == 7  # seeds' worst: 590, 123, 610
    assert ppo["iqm"] == pytest.approx(np.mean([123.0, 590.0, 610.0]))  # IQM of 3 values keeps all 3
    assert 0.0 <= nr["lo"] <= nr["poi"] <= nr["hi"] <= 1.0
    text = (out / "stats.md").read_text()
    assert "IQM" in text and "Probability of improvement" in text


def test_table_budget_override_and_figure_functions_on_raw_frames(built, tmp_path):
    import os

    from asabench.report import figures, tables
    from asabench.report.common import CellIndex

    root, _, _ = built
    reg = Registry(root)
    runs, evals = reg.runs_frame(), reg.evaluations_frame()
    cells = CellIndex.from_frames(evals, runs)
    long = tables.table_long(cells, 2, [PEND], {PEND: 0.10})
    by = long.set_index("method")
    assert by.at["nr", "train_eta"] == 0.10 and by.at["nr", "mean"] == pytest.approx(780.0)  # NR trained at 0.10
    assert np.isnan(by.at["na", "mean"]) and by.at["na", "ours"] == "—"  # no NA run at (0.10, 0.10)
    files = figures.fig6_vulnerability(evals, tmp_path, runs=runs)
    assert [(f.task, f.empty) for f in files] == [(PEND, False), (CHEE, False)]
    assert all(os.path.isfile(f) for f in files)  # FigureFile is path-like
    files = figures.fig3_learning_curves(reg.curves_frame(), tmp_path, tasks=[PEND, "FingerSpin"], runs=runs)
    assert [f.empty for f in files] == [False, True]
    # the synthetic runs keep the default 1:1 schedule; PPO has no adversary and is not named
    assert "For NR-PPO, ATLA-PPO the steps count both players' phases, which alternate: the protagonist " \
           "learned in 50% of them." in files[0].caption
    two_to_one = runs.copy()
    two_to_one["config_json"] = two_to_one["config_json"].str.replace("{", '{"protagonist_phase": 2, ', n=1, regex=False)
    (fig,) = figures.fig3_learning_curves(reg.curves_frame(), tmp_path, tasks=[PEND], runs=two_to_one)
    assert "learned in 67% of them." in fig.caption


def test_figure8_says_when_a_scale_changes_no_return(built, tmp_path, request):
    from asabench.report import figures

    root, _, _ = built
    reg = Registry(root)
    runs, evals = reg.runs_frame(), reg.evaluations_frame()
    (fig,) = figures.fig8_model_change(evals, tmp_path, tasks=[PEND], runs=runs)
    assert not fig.empty and "changed no method's return" not in fig.caption  # the synthetic returns move
    # A model with nothing to damp: every damping-scaled evaluation returns what the nominal one does.
    flat = evals.copy()
    nominal = flat[(flat.mass_scale == 1.0) & (flat.damping_scale == 1.0) & (flat.attack == "none")]
    for i in flat.index[(flat.damping_scale != 1.0)]:
        same = nominal[nominal.run_id == flat.at[i, "run_id"]].iloc[0]
        for col in ("mean", "std", "returns"):
            flat.at[i, col] = same[col]
    drawn = request.getfixturevalue("errorbars")  # the flat figure's bars only
    (fig,) = figures.fig8_model_change(flat, tmp_path, tasks=[PEND], runs=runs)
    assert "Scaling the damping changed no method's return by 0.1%: the model may have" in fig.caption
    assert "mass" not in fig.caption.split("Scaling the")[1]
    # the note spans the top of the damping panel, so the y range leaves room for it above every bar
    assert drawn
    for ax, y, (_, up) in drawn:
        lo, hi = ax.get_ylim()
        assert (y + up).max() <= lo + 0.9 * (hi - lo)


def test_the_index_says_what_the_suite_is_and_where_its_numbers_come_from(built):
    _, out, _ = built
    md = (out / "index.md").read_text()
    head = md.split("## How the numbers are computed")[0]
    assert "Suite: synthetic, not a result." in head
    assert "(the line under every figure): asabench · suite synthetic · on test · code test-abc · report " in head


def test_figures_carry_their_provenance():
    from asabench.report.sources import figure_stamp

    prov = {"devices": ["gpu:NVIDIA H100 80GB HBM3 x1", "gpu:NVIDIA H200 x1"],
            "code_versions": ["a8e37cf1484a5384c14773fdbe65dc25c443871d", "c027411-dirty"],
            "generated": "2026-12-15T00:24:28+00:00", "report_code_version": "886cc5247d"}
    assert figure_stamp(prov, "quick") == ("asabench · suite quick · on NVIDIA H100 80GB HBM3, NVIDIA H200 · "
                                           "code a8e37cf, c027411-dirty · report 2026-12-15 (code 886cc52)")
    assert figure_stamp({**prov, "devices": [], "code_versions": []}) == (
        "asabench · on none recorded · code none recorded · report 2026-12-15 (code 886cc52)")
    # only commit hashes are shortened; more than three versions are counted, not listed
    odd = {**prov, "code_versions": ["v0.10.12", "unknown", "v0.1.0-12-g886cc52", "abcdef0123456-dirty"]}
    assert "code v0.10.12, unknown, v0.1.0-12-g886cc52 +1 more ·" in figure_stamp(odd)


def test_empty_registry(tmp_path):
    from asabench.report import build_report

    Registry(tmp_path / "results")
    manifest = build_report(tmp_path / "results", tmp_path / "report")
    assert len(manifest["figures"]) == 6 and manifest["empty_figures"] == manifest["figures"]
    md = (tmp_path / "report" / "table4.md").read_text()
    row = _row(md, "ASA-PPO")
    assert "922.4 ± 61.4" in row and row.count("—") == 3
    html = (tmp_path / "report" / "index.html").read_text()
    assert all((tmp_path / "report" / ref).is_file() for ref in _local_refs(html))
    with pytest.raises(FileNotFoundError):
        build_report(tmp_path / "nowhere", tmp_path / "report2")


def _local_refs(html: str) -> list[str]:
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    return [r for r in refs if not r.startswith(("#", "http:", "https:", "mailto:"))]


def test_index_references_only_existing_files(built):
    _, out, manifest = built
    html = (out / "index.html").read_text()
    refs = _local_refs(html)
    assert len([r for r in refs if r.endswith(".png")]) == len(manifest["figures"])
    for ref in refs:
        assert (out / ref).is_file(), ref
    assert "Provenance" in html and "test-abc" in html and "cpu:test" in html
    assert "500.0 ± 20.0" in html and "932.5 ± 41.6" in html
    md = (out / "index.md").read_text()
    for ref in re.findall(r"\]\(([^)#][^)]*)\)", md):
        assert (out / ref).is_file(), ref


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


CHECK_SCRIPT = """<script>
window.addEventListener('load', function () {
  var out = [];
  document.querySelectorAll('img').forEach(function (im) {
    out.push([im.getAttribute('src'), im.complete && im.naturalWidth > 0]);
  });
  var pre = document.createElement('pre'); pre.id = 'imgcheck';
  pre.textContent = JSON.stringify(out); document.body.appendChild(pre);
});
</script>"""


def test_html_renders_in_chromium(built, tmp_path):
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (apt-get install chromium); HTML rendering not checked")
    _, out, manifest = built
    flags = [browser, "--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars",
             "--allow-file-access-from-files", f"--user-data-dir={tmp_path / 'profile'}"]
    shot = tmp_path / "index.png"
    subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1280,4000", (out / "index.html").as_uri()],
                   capture_output=True, timeout=60, check=False)
    assert shot.is_file() and shot.stat().st_size > 20_000
    import matplotlib.image as mpimg

    assert float(np.std(mpimg.imread(shot)[..., :3])) > 0.02
    probe = out / "_imgcheck.html"  # next to the PNGs so relative links resolve
    try:
        probe.write_text((out / "index.html").read_text().replace("</body>", CHECK_SCRIPT + "</body>"))
        dom = subprocess.run(flags + ["--virtual-time-budget=10000", "--dump-dom", probe.as_uri()],
                             capture_output=True, text=True, timeout=60, check=False).stdout
    finally:
        probe.unlink(missing_ok=True)
    found = re.search(r'<pre id="imgcheck">(.*?)</pre>', dom, re.S)
    assert found, "chromium did not run the image check"
    import html as _html

    loaded = json.loads(_html.unescape(found.group(1)))
    assert len(loaded) == len(manifest["figures"])
    assert all(ok for _, ok in loaded), [src for src, ok in loaded if not ok]


def test_provenance_counts_every_version_and_device_a_resumed_run_ran_under():
    from asabench.report.sources import mixed_runs, trained_under

    runs = pd.DataFrame({"run_id": ["a", "b", "c"], "code_version": ["v2", "v2", "v1"],
                         "device": ["H200", "H200", "H100"]})
    segments = pd.DataFrame({
        "run_id": ["a", "a", "a", "b"], "from_step": [0, 70, 90, 0],
        "code_version": ["v1", "v2", "v2", "v2"], "device": ["H100", "H200", "H200", "H200"],
        "host": "h", "started": [1.0, 2.0, 3.0, 1.0]})
    got = trained_under(runs, segments)
    # a: both stretches; b: its one segment; c (no segments, an old registry): its runs row.
    assert sorted(map(tuple, got.to_numpy())) == [("a", "v1", "H100"), ("a", "v2", "H200"),
                                                  ("b", "v2", "H200"), ("c", "v1", "H100")]
    mixed = mixed_runs(runs, segments)
    assert list(mixed["run_id"]) == ["a", "a"] and list(mixed["from_step"]) == [0, 70]
    assert mixed_runs(runs, None).empty and mixed_runs(runs, segments[segments.run_id == "b"]).empty
    # The provenance tables count runs, not stretches: d ran under v1 on two cards, so v1 counts it once.
    from asabench.report.render import Doc
    from asabench.report.sources import add_provenance, provenance

    runs2 = pd.DataFrame({"run_id": ["d"], "code_version": ["v1"], "device": ["H200"], "kind": "train",
                          "status": "completed", "task": "T", "method": "ppo", "eta": 0.0, "kappa": 0.0,
                          "config_hash": "h", "seed": 0, "num_timesteps": 10})
    seg2 = pd.DataFrame({"run_id": ["d", "d", "d"], "from_step": [0, 5, 8], "code_version": ["v1", "v1", None],
                         "device": ["H100", "H200", None], "host": "h", "started": [1.0, 2.0, 3.0]})
    evals = pd.DataFrame(columns=["code_version", "device"])
    prov = provenance(runs2, pd.DataFrame(), evals, {}, "reg", seg2)
    assert prov["code_versions"] == ["v1"] and prov["devices"] == ["H100", "H200"]  # no "(none)"
    doc = Doc("t")
    add_provenance(doc, prov, runs2, evals, None, seg2)
    text = doc.to_markdown()
    assert "| v1 | 1 |" in text and "| H100 | 1 |" in text and "| H200 | 1 |" in text, text
    two_none = pd.DataFrame({"run_id": ["e", "e", "e"], "from_step": [0, 5, 9], "code_version": ["v1", None, None],
                             "device": [None, None, None], "host": "h", "started": [1.0, 2.0, 3.0]})
    assert list(mixed_runs(pd.DataFrame({"run_id": ["e"]}), two_none)["from_step"]) == [0, 5]  # None == None


def test_curve_runs_interpolates_each_run_inside_its_own_range_only():
    from asabench.report.series import curve_mean_std, curve_runs

    pts = pd.DataFrame({"run_id": ["a", "a", "a", "b", "b"], "step": [0, 10, 20, 0, 10],
                        "value": [0.0, 10.0, 30.0, 5.0, 7.0]})
    pts = pd.concat([pts, pd.DataFrame({"run_id": ["c", "c"], "step": [5, 20], "value": [1.0, 4.0]})])
    grid, y = curve_runs(pts)
    np.testing.assert_array_equal(grid, [0, 5, 10, 20])
    np.testing.assert_allclose(y[0], [0, 5, 10, 30])            # a: every grid step
    np.testing.assert_allclose(y[1], [5, 6, 7, np.nan])         # b ends at 10: nothing after
    np.testing.assert_allclose(y[2], [np.nan, 1, 2, 4])         # c starts at 5: nothing before
    _, mean, std, n = curve_mean_std(pts)
    assert n == 3
    np.testing.assert_allclose(mean, [2.5, 4.0, (10 + 7 + 2) / 3, 17.0])
    np.testing.assert_allclose(std[-1], np.std([30.0, 4.0]))


def test_diagnostics_figure_only_for_tasks_that_stored_diagnostics(tmp_path, monkeypatch):
    from PIL import Image

    from asabench.report.figures import diagnostics_figures

    rows = []
    for method, eta in (("ppo", 0.0), ("asa", 0.05)):
        for seed in range(2):
            rid = f"pendulumswingup-{method}-x-s{seed}"
            for step in (10, 20, 30):
                rows.append((rid, step, "protagonist/entropy", 1.0 - step / 100, "PendulumSwingup", method, eta, eta))
                rows.append((rid, step, "train", 100.0 + step, "PendulumSwingup", method, eta, eta))
                if method == "asa":
                    rows.append((rid, step, "adversary/entropy", 0.5, "PendulumSwingup", method, eta, eta))
            rows.append((rid.replace("pendulumswingup", "cheetahrun"), 10, "train", 1.0, "CheetahRun", method, eta, eta))
    curves = pd.DataFrame(rows, columns=["run_id", "step", "kind", "value", "task", "method", "eta", "kappa"])
    runs = pd.DataFrame({"run_id": curves["run_id"].unique(), "kind": "train"})
    files = diagnostics_figures(curves, tmp_path, None, runs)
    assert [(f.figure, f.task, f.empty) for f in files] == [("diagnostics", "PendulumSwingup", False)]
    with Image.open(files[0].path) as im:
        assert im.size[0] > 400 and im.size[1] > 300
    assert not (tmp_path / "diagnostics_CheetahRun.png").exists()  # only training returns stored there
    assert diagnostics_figures(curves[curves.kind == "train"], tmp_path / "none", None, runs) == []
    # As in Figures 3 and 7, a learned adversary's steps count both players' phases.
    from asabench.report import figures

    drawn = {}
    monkeypatch.setattr(figures, "save", lambda fig, path, figure, task, caption, stamp="": drawn.setdefault(figure, fig))
    diagnostics_figures(curves, tmp_path / "again", None, runs)
    bottom = [ax.get_xlabel() for ax in drawn["diagnostics"].axes if ax.get_xlabel()]  # PPO's last row is empty
    assert bottom == ["environment steps (both players')"], bottom


def test_training_stability_counts_each_seed_from_its_clean_eval_curve(tmp_path):
    """Hand-made curves with known outcomes: learned and kept, never learned, learned and dropped,
    paused, failed, a second config of one seed, and a task where nothing learned. An attacker's
    curve (far higher), 'train' curves and non-finite points must not count."""
    from asabench import runner
    from asabench.report import build_report
    from asabench.report.stability import stability_frame

    reg = Registry(tmp_path / "results")

    def run(method, seed, eval_curve, end="completed", kind="train", parent=None, task=PEND, steps=3000):
        eta = 0.0 if method == "ppo" else 0.05
        cfg = {"env": task, "method": method, "eta": eta, "kappa": eta, "seed": seed, "parent": parent,
               "num_timesteps": steps}
        rid = make_run_id(kind, cfg, seed)
        reg.claim_run(rid, kind=kind, task=task, method=method, eta=eta, kappa=eta, seed=seed, config=cfg,
                      code_version="test-abc", packages={}, device="cpu:test", num_timesteps=steps, parent=parent)
        reg.add_curve(rid, "eval", list(zip(range(0, 1000 * len(eval_curve), 1000), eval_curve)))
        reg.add_curve(rid, "train", [(0, 0.0), (3000, 9999.0)])
        if end == "completed":
            reg.complete_run(rid, steps)
        elif end is not None:
            reg.fail_run(rid, end)
        return rid

    ppo = run("ppo", 0, [0.0, 400.0, 900.0])  # the task's best completed peak: 900; learned means >= 450
    run("asa", 0, [0.0, 800.0, 820.0])  # learned and kept
    run("asa", 1, [0.0, 100.0, 200.0])  # never learned
    run("asa", 2, [0.0, 850.0, 300.0])  # learned, then ended below half its peak
    run("asa", 3, [0.0, 1900.0], end=runner.PAUSED)  # paused: not final, and not the task's bar either
    run("asa", 4, [0.0, 600.0, float("nan")], end="diverged: non-finite parameters")
    run("asa", 0, [0.0, 10.0], steps=6000)  # seed 0 of another config: its own row
    run("asa", 0, [5000.0], kind="attack", parent=ppo)  # an attacker's curve would raise the bar to 2500
    run("ppo", 0, [0.0, 30.0, float("inf"), 50.0], task=CHEE)  # nothing learned: 50 < a tenth of 1000

    frame = stability_frame(reg.curves_frame(), reg.runs_frame())
    assert list(zip(frame["task"], frame["method"], frame["num_timesteps"])) == [
        (PEND, "ppo", 3000), (PEND, "asa", 3000), (PEND, "asa", 6000), (CHEE, "ppo", 3000)]
    asa = frame.iloc[1]
    assert (asa["n_seeds"], asa["n_completed"]) == (5, 3)
    assert json.loads(asa["seeds"]) == [0, 1, 2, 3, 4]
    assert json.loads(asa["finals"]) == [820.0, 200.0, 300.0, 1900.0, 600.0]
    assert json.loads(asa["peaks"]) == [820.0, 200.0, 850.0, 1900.0, 600.0]
    assert (asa["n_not_learned"], asa["n_dropped"], asa["n_unfinished"], asa["n_failed"]) == (1, 1, 1, 1)
    assert asa["iqm_final"] == pytest.approx(440.0)  # completed seeds only; with 3 the IQM is their mean
    assert frame.iloc[2][["n_seeds", "n_not_learned"]].tolist() == [1, 1]  # 10 < 450
    assert frame.iloc[0][["n_seeds", "n_not_learned", "n_dropped"]].tolist() == [1, 0, 0]
    assert frame.iloc[3]["n_not_learned"] == 1 and json.loads(frame.iloc[3]["peaks"]) == [50.0]

    out = tmp_path / "report"
    build_report(tmp_path / "results", out)
    assert len(pd.read_csv(out / "stats_stability.csv")) == 4
    rows = [ln for ln in (out / "index.md").read_text().splitlines() if ln.startswith(f"| {PEND} | ASA-PPO |")]
    assert len(rows) == 2
    assert ("s0: 820 (820); s1: 200 (200); s2: 300 (850); s3: 1900 (1900, paused at 1e+03 steps); "
            "s4: 600 (600, failed at 1e+03 steps)") in rows[0] and rows[0].endswith("| 1 | 1 | 1 | 1 |")


def test_evaluations_made_before_a_run_trained_further_are_left_out(tmp_path):
    # Versions before 933a724 (session 10) could evaluate a paused run and kept that row when it
    # resumed (today a resume drops the run's evaluations). The row scored earlier weights and must
    # not stand in the cell beside the final weights' row; the segments say when the last stretch began.
    import sqlite3

    from asabench.report.common import CLOCK_SLACK_S, CellIndex

    reg = Registry(tmp_path)
    victim = _train(reg, PEND, "ppo", 0.0, 0.0, 0)
    attacker = _attacker(reg, victim, "hybrid", 0.05, 0.05, 0, "t")
    _eval(reg, victim, PEND, "ppo", 0, "none", value=(800.0, 5.0))
    _eval(reg, victim, PEND, "ppo", 0, "hybrid", 0.05, 0.05, attacker=attacker, value=(300.0, 5.0))
    db = sqlite3.connect(tmp_path / "registry.sqlite")
    rows = db.execute("SELECT * FROM evaluations ORDER BY mean DESC").fetchall()
    cols = [d[0] for d in db.execute("SELECT * FROM evaluations").description]
    made = time.time() - 10 * CLOCK_SLACK_S  # what an old registry held: rows from before a resume
    for row, mean in zip(rows, (100.0, 50.0)):
        legacy = dict(zip(cols, row), eval_id="legacy-" + row[0], mean=mean, created=made)
        db.execute(f"INSERT INTO evaluations VALUES ({', '.join('?' * len(cols))})", [legacy[c] for c in cols])
    # Both runs' last stretch began after those rows; a row within the clock slack would be kept.
    db.execute("UPDATE run_segments SET started = ?", (made + 2 * CLOCK_SLACK_S,))
    db.commit()
    db.close()
    runs, evals, segments = reg.runs_frame(), reg.evaluations_frame(), reg.segments_frame()
    assert len(evals) == 4

    cells = CellIndex.from_frames(evals, runs, segments)
    assert cells.get(PEND, "ppo", (0.0, 0.0), "none", (0.0, 0.0))["mean"] == pytest.approx(800.0)
    assert cells.get(PEND, "ppo", (0.0, 0.0), "hybrid", (0.05, 0.05))["mean"] == pytest.approx(300.0)
    assert cells.notes["before_last_training"] == 2
    # Without the segments the rule cannot apply, and the lower (stale) rows win their cells.
    old = CellIndex.from_frames(evals, runs)
    assert old.get(PEND, "ppo", (0.0, 0.0), "none", (0.0, 0.0))["mean"] == pytest.approx(100.0)
    assert old.get(PEND, "ppo", (0.0, 0.0), "hybrid", (0.05, 0.05))["mean"] == pytest.approx(50.0)
    # The attacker alone trained further: only the row it attacked in is stale.
    segments["started"] = np.where(segments["run_id"] == attacker, made + 2 * CLOCK_SLACK_S, made - CLOCK_SLACK_S)
    by_attacker = CellIndex.from_frames(evals, runs, segments)
    assert by_attacker.notes["before_last_training"] == 1
    assert by_attacker.get(PEND, "ppo", (0.0, 0.0), "none", (0.0, 0.0))["mean"] == pytest.approx(100.0)
    assert by_attacker.get(PEND, "ppo", (0.0, 0.0), "hybrid", (0.05, 0.05))["mean"] == pytest.approx(300.0)
    # A row made just before the last start (a skewed clock, not a resume) is kept.
    segments["started"] = made + 0.5 * CLOCK_SLACK_S
    assert CellIndex.from_frames(evals, runs, segments).notes["before_last_training"] == 0
    from asabench.report import build_report

    build_report(tmp_path, tmp_path / "report")
    assert "2 made before their run or attacker trained further" in (tmp_path / "report" / "index.md").read_text()


def test_a_transfer_attacker_stays_out_of_the_cells_and_is_counted(tmp_path):
    # The tables read "an attacker trained afresh against each protagonist"; `eval --attacker` may
    # name another victim's attacker, and the strongest row would otherwise win the cell. An
    # attacker of the same victim trained at another budget is bounded by the cell's budget all
    # the same (Figure 5's grid relies on it) and competes as any other.
    from asabench.report.common import CellIndex

    reg = Registry(tmp_path)
    v0, v1 = _train(reg, PEND, "ppo", 0.0, 0.0, 0), _train(reg, PEND, "ppo", 0.0, 0.0, 1)
    own0 = _attacker(reg, v0, "hybrid", 0.05, 0.05, 0, "own")
    own1 = _attacker(reg, v1, "hybrid", 0.05, 0.05, 1, "own")
    wider = _attacker(reg, v0, "hybrid", 0.1, 0.1, 0, "wider")
    _eval(reg, v0, PEND, "ppo", 0, "hybrid", 0.05, 0.05, attacker=own0, value=(300.0, 5.0))
    _eval(reg, v1, PEND, "ppo", 1, "hybrid", 0.05, 0.05, attacker=own1, value=(400.0, 5.0))
    _eval(reg, v0, PEND, "ppo", 0, "hybrid", 0.05, 0.05, attacker=own1, value=(50.0, 5.0))  # another victim's
    _eval(reg, v0, PEND, "ppo", 0, "hybrid", 0.05, 0.05, attacker=wider, value=(250.0, 5.0))  # another budget
    runs, evals = reg.runs_frame(), reg.evaluations_frame()
    cells = CellIndex.from_frames(evals, runs)
    assert cells.notes["transfer_attacker"] == 1
    assert cells.seed_means(PEND, "ppo", (0.0, 0.0), "hybrid", (0.05, 0.05)) == {v0: 250.0, v1: 400.0}
    # Without the runs frame nothing says whom an attacker was trained against: the strongest row wins.
    assert CellIndex.from_frames(evals).seed_means(PEND, "ppo", (0.0, 0.0), "hybrid", (0.05, 0.05))[v0] == 50.0
    from asabench.report import build_report

    build_report(tmp_path, tmp_path / "report")
    assert "1 with an attacker trained against another victim" in (tmp_path / "report" / "index.md").read_text()


def test_runs_of_two_configs_sharing_a_seed_number_are_both_members_of_a_cell(tmp_path):
    # The mixed-config warning says the cell pools such runs; it must, not keep one row per seed
    # number (which took a table's "seed 0" from one config and another table's from the other).
    from asabench.report.common import CellIndex

    reg = Registry(tmp_path)
    ids = []
    for extra, clean, attacked in (({}, 900.0, 100.0), ({"entropy_estimator": "tanh"}, 800.0, 300.0)):
        cfg = {"env": PEND, "method": "ppo", "eta": 0.0, "kappa": 0.0, "seed": 0, **extra}
        rid = make_run_id("train", cfg, 0)
        reg.claim_run(rid, kind="train", task=PEND, method="ppo", eta=0.0, kappa=0.0, seed=0, config=cfg,
                      code_version="v", packages={}, device="cpu:test", num_timesteps=10)
        reg.complete_run(rid, 10)
        atk = _attacker(reg, rid, "hybrid", 0.05, 0.05, 0, rid)
        _eval(reg, rid, PEND, "ppo", 0, "none", value=(clean, 5.0))
        _eval(reg, rid, PEND, "ppo", 0, "hybrid", 0.05, 0.05, attacker=atk, value=(attacked, 5.0))
        ids.append(rid)
    cells = CellIndex.from_frames(reg.evaluations_frame(), reg.runs_frame())
    clean = cells.get(PEND, "ppo", (0.0, 0.0), "none", (0.0, 0.0))
    attacked = cells.get(PEND, "ppo", (0.0, 0.0), "hybrid", (0.05, 0.05))
    assert clean["n_seeds"] == attacked["n_seeds"] == 2 and cells.notes["duplicates"] == 0
    # The lower-middle of two members is the lower one, in each cell.
    assert (clean["mean"], clean["run_id"]) == (800.0, ids[1]) and (attacked["mean"], attacked["run_id"]) == (100.0, ids[0])


def test_a_cell_pooling_runs_of_two_configs_is_a_warning(tmp_path):
    # A cell is keyed by task, method and budget: seeds trained under another config (here the
    # entropy estimator) would be pooled as replicas without a word, so the report says so first.
    from asabench.cli import app
    from typer.testing import CliRunner

    reg = Registry(tmp_path)
    for seed, extra in ((0, {}), (1, {}), (2, {"entropy_estimator": "tanh"})):
        cfg = {"env": PEND, "method": "ppo", "eta": 0.0, "kappa": 0.0, "seed": seed, **extra}
        rid = make_run_id("train", cfg, seed)
        reg.claim_run(rid, kind="train", task=PEND, method="ppo", eta=0.0, kappa=0.0, seed=seed, config=cfg,
                      code_version="v", packages={}, device="cpu:test", num_timesteps=10)
        reg.complete_run(rid, 10)
        _eval(reg, rid, PEND, "ppo", seed, "none")
    result = CliRunner().invoke(app, ["report", "--results", str(tmp_path), "--out", str(tmp_path / "r")],
                                env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "Warning: 1 protagonist cell(s) pool runs trained under different configurations" in text
    assert f"{PEND} PPO at (0, 0): 2 configs" in text
    index = (tmp_path / "r" / "index.md").read_text()
    assert "Warning: 1 protagonist cell(s)" in index
    assert json.loads((tmp_path / "r" / "manifest.json").read_text())["provenance"]["cells_with_mixed_configs"] == 1


def test_evaluations_with_diverged_episodes_are_a_warning(tmp_path):
    # A diverged episode's return stops at the divergence: a cell holding some understates the
    # policy, so the report names those rows first and lists them all in diverged.csv.
    from asabench.report import build_report

    reg = Registry(tmp_path)
    for seed in SEEDS:
        rid = _train(reg, PEND, "ppo", 0.0, 0.0, seed)
        _eval(reg, rid, PEND, "ppo", seed, "none")
        m, s = mean_std(PEND, "ppo", seed, "none", mass=2.0)
        reg.put_evaluation(dict(run_id=rid, attack="none", mass_scale=2.0, episodes=20, deterministic=True,
                                backend="mjx", returns=returns(m, s), diverged=seed, device="cpu:test"))
        # a stochastic row of the same cell is superseded by the deterministic one: in no number
        reg.put_evaluation(dict(run_id=rid, attack="none", mass_scale=2.0, episodes=20, deterministic=False,
                                backend="mjx", returns=returns(m, s), diverged=20, device="cpu:test"))
    manifest = build_report(tmp_path, tmp_path / "r")
    assert len(manifest["warnings"]) == 1
    warning = manifest["warnings"][0]
    assert warning.startswith("Warning: 3 evaluation episode(s) in 2 row(s) ended in a diverged simulation")
    assert f"{PEND} PPO under none (0, 0) mass 2 damping 1: 1 of 20" in warning
    assert warning in (tmp_path / "r" / "index.md").read_text()
    listed = pd.read_csv(tmp_path / "r" / "diverged.csv")
    assert sorted(listed["diverged"]) == [1, 2] and set(listed["mass_scale"]) == {2.0}
    prov = json.loads((tmp_path / "r" / "manifest.json").read_text())["provenance"]
    assert prov["diverged_episodes"] == 3 and prov["evaluations_divergence_not_counted"] == 3  # the clean rows
    assert "3 of those rows were stored before asabench counted them" in (tmp_path / "r" / "index.md").read_text()


def test_the_synthetic_report_has_no_warning(built):
    _, _, manifest = built  # every cell's seeds share one config there
    assert manifest["warnings"] == [] and "Warning:" not in Path(manifest["index_md"]).read_text()


def test_a_task_without_a_table_budget_takes_the_one_its_protagonists_were_trained_at():
    from asabench.report.common import inferred_table_budget

    runs = pd.DataFrame({"kind": ["train", "train", "train", "attack", "train", "train", "train"],
                         "task": ["CartpoleBalance"] * 4 + ["WalkerWalk", "WalkerWalk", PEND],
                         "method": ["ppo", "asa", "nr", "asa", "nr", "atla", "asa"],
                         "eta": [0.0, 0.1, 0.1, 0.3, 0.1, 0.0, 0.2],
                         "kappa": [0.0, 0.1, 0.0, 0.3, 0.0, 0.2, 0.2]})
    tasks = ["CartpoleBalance", "WalkerWalk", PEND, "FingerSpin"]
    # Cartpole: one training budget (the attacker's 0.3 is not a protagonist's); Walker: two, so none
    # is read off; the paper's tasks and those the suite names keep theirs.
    assert inferred_table_budget(runs, tasks, None) == {"CartpoleBalance": 0.1}
    assert inferred_table_budget(runs, tasks, {"CartpoleBalance": 0.3}) == {}
    assert inferred_table_budget(runs.iloc[:0], tasks, None) == {}


def test_configs_csv_names_protagonists_by_method_and_attackers_by_attack():
    from asabench.report.sources import config_table

    runs = pd.DataFrame({"kind": ["train", "train", "attack", "attack"], "task": ["T"] * 4,
                         "method": ["asa", "asa", "asa", "nr"], "eta": [0.1, 0.1, 0.1, 0.1],
                         "kappa": [0.1, 0.1, 0.1, 0.0], "config_hash": ["a", "a", "b", "c"], "seed": [0, 1, 0, 0],
                         "num_timesteps": [100] * 4, "status": ["completed", "paused", "completed", "completed"]})
    table = config_table(runs)
    assert list(table["method"]) == ["hybrid attacker", "action attacker", "ASA-PPO"]
    assert table.iloc[-1]["seeds"] == "0,1" and table.iloc[-1]["status"] == "completed 1, paused 1"
    assert set(table["seed_groups"]) == {"not recorded"}  # no segments: nothing says how they trained


def test_configs_csv_says_which_seeds_trained_in_one_program():
    from asabench.report.sources import config_table

    runs = pd.DataFrame({"run_id": ["r0", "r1", "r2", "q0"], "kind": ["train"] * 4, "task": ["T"] * 4,
                         "method": ["ppo", "ppo", "ppo", "asa"], "eta": [0.0, 0.0, 0.0, 0.1], "kappa": [0.0, 0.0, 0.0, 0.1],
                         "config_hash": ["a", "a", "a", "b"], "seed": [0, 1, 2, 0], "num_timesteps": [100] * 4,
                         "status": ["completed"] * 4})
    # r0 and r1 in one program; r1 resumed with r2 in another (r1 also appears in both); q0 from an old registry
    segments = pd.DataFrame({"run_id": ["r0", "r1", "r1", "r2", "q0"], "from_step": [0, 0, 50, 50, 0],
                             "seeds": ["0,1", "0,1", "1,2", "1,2", None]})
    table = config_table(runs, segments).set_index("method")
    assert table.loc["PPO", "seed_groups"] == "0,1 | 1,2"
    assert table.loc["ASA-PPO", "seed_groups"] == "not recorded"
    segments.loc[3, "seeds"] = None  # r2's only stretch unrecorded
    assert config_table(runs, segments).set_index("method").loc["PPO", "seed_groups"] == \
        "0,1 | 1,2 | not recorded for 1 run(s)"


def test_figure5_change_is_one_agents_own(tmp_path):
    """Fig. 5 divides the cross-type return of Fig. 4's median seed by that same seed's return.
    Here the same-type median is seed 1 (200); under the cross attack seed 1 scores 100, while
    the cross cell's own median (seed 2, 200) would give a spurious 0%."""
    from asabench.report.common import CellIndex
    from asabench.report.series import cross_type_grid

    reg = Registry(tmp_path)
    same, cross = {0: 100.0, 1: 200.0, 2: 300.0}, {0: 300.0, 1: 100.0, 2: 200.0}
    for seed in SEEDS:
        rid = _train(reg, PEND, "nr", 0.05, 0.0, seed)
        _eval(reg, rid, PEND, "nr", seed, "co-trained", 0.05, 0.0, value=(same[seed], 1.0))
        _eval(reg, rid, PEND, "nr", seed, "obs", 0.0, 0.05, value=(cross[seed], 1.0))
    cells = CellIndex.from_frames(reg.evaluations_frame(), reg.runs_frame())
    src, rows, cols, vals = cross_type_grid(cells, PEND, "nr")
    assert (src, rows, cols) == ("co-trained", [0.05], [0.05])
    np.testing.assert_allclose(vals, [[-50.0]])


def test_report_csvs_keep_values_and_drop_subtraction_noise(tmp_path):
    from asabench.report.render import write_csv

    delta = 839.05 - 932.5  # -93.45000000000005 in binary floating point
    assert repr(delta) != "-93.45"
    write_csv(pd.DataFrame({"delta": [delta, np.nan], "steps": [2e8, 123456789.0], "mean": [765.75, 0.1 + 0.2]}),
              tmp_path / "t.csv")
    lines = (tmp_path / "t.csv").read_text().splitlines()
    assert lines == ["delta,steps,mean", "-93.45,200000000,765.75", ",123456789,0.3"]


def test_std_bars_stop_at_the_return_range():
    from asabench.report.figures import dodge, std_bars

    # (mean, std) -> (down, up), worked by hand for a return range [0, 1000]
    bars = std_bars([800.0, 100.0, 500.0, 0.0], [300.0, 250.0, 100.0, 0.0], 1000.0)
    assert bars.tolist() == [[300.0, 100.0, 100.0, 0.0], [200.0, 250.0, 100.0, 0.0]]
    # three series over budgets 0.05 apart take half of the gap, centred on the budget
    grid = [0.05, 0.10, 0.20]
    assert np.allclose(dodge([0.05, 0.10, 0.20], 3, 0, grid, share=0.5),
                       [0.05 - 0.025 / 3, 0.10 - 0.025 / 3, 0.20 - 0.025 / 3])
    assert np.allclose(dodge([0.05, 0.10], 3, 1, grid), [0.05, 0.10])
    # a series with fewer budgets moves by the same step as the others
    assert np.allclose(dodge([0.05, 0.20], 3, 2, grid, share=0.5), [0.05 + 0.025 / 3, 0.20 + 0.025 / 3])


def test_figures_6_and_8_draw_no_bar_outside_the_return_range(built, tmp_path, errorbars):
    from asabench.report import figures

    root, _, _ = built
    reg = Registry(root)
    runs, evals = reg.runs_frame(), reg.evaluations_frame()
    evals["std"] = 700.0  # wider than any mean's distance to 0 or to 1000
    figures.fig6_vulnerability(evals, tmp_path, runs=runs)
    figures.fig8_model_change(evals, tmp_path, tasks=[PEND], runs=runs)
    assert errorbars
    for _, y, (down, up) in errorbars:
        assert (y - down >= -1e-9).all() and (y + up <= 1000.0 + 1e-9).all()


def test_figures_6_and_8_of_a_report_cut_bars_at_the_tasks_own_return_range(tmp_path, errorbars):
    # build_report once drew them without the runs, so a 500-step task's bars and captions said [0, 1000].
    from asabench.report import build_report

    reg = Registry(tmp_path)
    rid = _train(reg, PEND, "ppo", 0.0, 0.0, 0, episode_length=500)
    _eval(reg, rid, PEND, "ppo", 0, "none", value=(400.0, 300.0))
    _eval(reg, rid, PEND, "ppo", 0, "random-action", eta=0.05, value=(420.0, 300.0))
    _eval(reg, rid, PEND, "ppo", 0, "none", mass=2.0, value=(450.0, 300.0))
    build_report(tmp_path, tmp_path / "report")
    index = (tmp_path / "report" / "index.md").read_text()
    for fig in ("Figure 6", "Figure 8"):
        caption = next(line for line in index.splitlines() if line.startswith(f"*{fig},"))
        assert "[0, 500]" in caption, caption
    assert errorbars
    for _, y, (down, up) in errorbars:
        assert (y + up <= 500.0 + 1e-9).all()


def test_a_cell_short_of_its_trained_seeds_says_so_in_the_table_and_the_warnings(tmp_path):
    # A seed that failed or was never evaluated drops out of the median, which then flatters the
    # method: "n=2" alone would read as if two seeds had been trained.
    from asabench.report import build_report
    from asabench.report.common import CellIndex

    reg = Registry(tmp_path)
    v0, v1, _ = (_train(reg, PEND, "ppo", 0.0, 0.0, s) for s in (0, 1, 2))
    cfg = {"env": PEND, "method": "ppo", "eta": 0.0, "kappa": 0.0, "seed": 3, "num_timesteps": 4000}
    failed = make_run_id("train", cfg, 3)
    reg.claim_run(failed, kind="train", task=PEND, method="ppo", eta=0.0, kappa=0.0, seed=3, config=cfg,
                  code_version="test-abc", packages={}, device="cpu:test", num_timesteps=4000)
    reg.fail_run(failed, "synthetic divergence")
    _eval(reg, v0, PEND, "ppo", 0, "none", value=(300.0, 5.0))
    reg.put_evaluation(dict(run_id=v1, attack="none", eta=0.0, kappa=0.0, attacker=None, mass_scale=1.0,
                            damping_scale=1.0, episodes=10, deterministic=True, backend="mjx",
                            returns=returns(200.0, 5.0, n=10), code_version="test-def", device="cpu:test"))
    cell = CellIndex.from_frames(reg.evaluations_frame(), reg.runs_frame()).get(PEND, "ppo", (0.0, 0.0), "none",
                                                                              (0.0, 0.0))
    # The median seed (of two, the lower) is the one with fewer episodes: uneven all the same.
    assert (cell["n_seeds"], cell["n_trained"], cell["episodes_min"], cell["episodes_max"]) == (2, 4, 10, 20)
    assert (cell["seed"], cell["episodes"], cell["code_version"]) == (1, 10, "test-def")

    out = tmp_path / "report"
    build_report(tmp_path, out)
    table2 = (out / "table2.md").read_text()
    assert "200.0 ± 5.0 (n=2 of 4)" in table2 and "\"n=k of K\": K seeds were trained" in table2
    index = (out / "index.md").read_text()
    assert "1 cell(s) hold fewer seeds than were trained (PendulumSwingup PPO trained at (0, 0) under none " \
           "(0, 0): 2 of 4)" in index
    assert "1 cell(s) score their seeds on different numbers of episodes" in index
    cells_csv = pd.read_csv(out / "cells.csv")
    assert cells_csv[["n_seeds", "n_trained", "episodes", "episodes_min", "episodes_max"]].values.tolist() == \
        [[2, 4, 10, 10, 20]]
    assert cells_csv["code_version"].tolist() == ["test-def"]
    # A cell whose trained seeds have no evaluation at all still says how many were trained.
    table3 = pd.read_csv(out / "table3.csv")
    assert table3.loc[(table3.method == "ppo") & (table3.task == PEND), ["n_seeds", "n_trained"]].values.tolist() == \
        [[0, 4]]


def test_a_cell_with_every_trained_seed_reads_n_alone_and_raises_no_warning(tmp_path):
    from asabench.report import build_report

    reg = Registry(tmp_path)
    for s in (0, 1):
        _eval(reg, _train(reg, PEND, "ppo", 0.0, 0.0, s), PEND, "ppo", s, "none", value=(300.0 + s, 5.0))
    build_report(tmp_path, tmp_path / "report")
    assert "300.0 ± 5.0 (n=2)" in (tmp_path / "report" / "table2.md").read_text()
    assert "n=k of K" not in (tmp_path / "report" / "table2.md").read_text()
    assert "fewer seeds than were trained" not in (tmp_path / "report" / "index.md").read_text()


def test_a_learning_curve_mean_goes_faint_where_a_seed_has_stopped_and_the_legend_says_so():
    # nanmean over whoever is left jumps when a run ends (here the best seed), which reads as a
    # learning step; the legend's n would count a seed the last points do not have.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from asabench.report.figures import _draw_runs, seed_legend
    from asabench.report.series import curve_runs

    pts = pd.DataFrame([{"run_id": r, "step": s, "value": v}
                        for r, top in (("a", 4), ("b", 4), ("c", 2)) for s in range(top + 1)
                        for v in [{"a": 10.0, "b": 20.0, "c": 90.0}[r] + s]])
    x, y = curve_runs(pts)
    assert seed_legend("η = 0.05", y) == "η = 0.05 (n=3, 2 at the end)"
    assert seed_legend("η = 0.05", y[:2], ", unfinished") == "η = 0.05 (n=2, unfinished)"
    fig, ax = plt.subplots()
    _draw_runs(ax, x, y, "k", "-", "mean")
    full, faint = ax.lines[0].get_ydata(), ax.lines[1].get_ydata()
    np.testing.assert_allclose(full[:3], [40.0, 41.0, 42.0])  # (10 + 20 + 90) / 3 + step
    assert np.isnan(full[3:]).all()
    np.testing.assert_allclose(faint[2:], [42.0, 18.0, 19.0])  # joins at step 2, then a and b only
    assert np.isnan(faint[:2]).all() and ax.lines[1].get_alpha() < 1 and len(ax.lines) == 2 + 3
    plt.close(fig)
    # Two grid points, one run without the second: the faint stretch is both points, no error.
    x2, y2 = curve_runs(pts[(pts["step"] <= 1) & ((pts["run_id"] != "c") | (pts["step"] == 0))])
    fig, ax = plt.subplots()
    _draw_runs(ax, x2, y2, "k", "-", "mean")
    np.testing.assert_allclose(ax.lines[1].get_ydata(), [40.0, 16.0])
    plt.close(fig)


def test_figure6_draws_every_attack_kind_that_can_be_evaluated_against_ppo():
    # A kind missing from PPO_ATTACKS is evaluated, stored, and silently left out of Figure 6.
    from asabench.attacks import ATTACKS
    from asabench.report.series import PPO_ATTACKS
    from asabench.report.style import ATTACK_STYLE

    expected = set(ATTACKS) - {"none", "co-trained"}  # co-trained: PPO has no training adversary
    assert set(PPO_ATTACKS) == expected and len(PPO_ATTACKS) == len(expected)
    assert set(PPO_ATTACKS) <= set(ATTACK_STYLE)


def test_the_all_tasks_iqm_divides_each_task_by_its_own_maximum_return(tmp_path):
    # A fixed 1000 would score a task whose episodes are 500 steps long at half its real share.
    from asabench.report import aggregates as agg
    from asabench.report.common import CellIndex, max_return

    reg = Registry(tmp_path)
    for task, length, value in ((PEND, 500, 250.0), (CHEE, 1000, 500.0)):
        for s in (0, 1, 2):
            cfg = {"env": task, "method": "ppo", "seed": s, "num_timesteps": 4000, "episode_length": length}
            rid = make_run_id("train", cfg, s)
            reg.claim_run(rid, kind="train", task=task, method="ppo", eta=0.0, kappa=0.0, seed=s, config=cfg,
                          code_version="test-abc", packages={}, device="cpu:test", num_timesteps=4000)
            reg.complete_run(rid, 4000)
            _eval(reg, rid, task, "ppo", s, "none", value=(value, 5.0))
    runs = reg.runs_frame()
    tops = {t: max_return(runs, t) for t in (PEND, CHEE)}
    assert tops == {PEND: 500.0, CHEE: 1000.0}
    cells = CellIndex.from_frames(reg.evaluations_frame(), runs)
    iqms = agg.iqm_frame(cells, [PEND, CHEE], {PEND: 0.05, CHEE: 0.1}, reps=50, max_returns=tops)
    both = iqms[iqms["scope"] == agg.ALL_TASKS].iloc[0]
    assert both["normalised"] and both["iqm"] == pytest.approx(0.5) and both["n_seeds"] == 6


def test_figures_4_and_5_put_the_training_budget_on_x_as_the_paper_does(tmp_path, monkeypatch):
    # The paper: "the horizontal axis indicates the perturbation strength of the adversary used
    # during the training of the protagonist, and the vertical axis ... during evaluation".
    from asabench.report import figures

    reg = Registry(tmp_path)
    for train in (0.05, 0.1):
        rid = _train(reg, PEND, "nr", train, 0.0, 0)
        for ev in (0.05, 0.1, 0.2):
            _eval(reg, rid, PEND, "nr", 0, "co-trained", ev, 0.0, value=(1000 * train + ev * 100, 1.0))
            _eval(reg, rid, PEND, "nr", 0, "obs", 0.0, ev, value=(500.0 - ev * 100, 1.0))
    drawn = {}

    def keep(fig, path, figure, task, caption, stamp=""):
        drawn[figure] = fig
        return figures.FigureFile(path, figure, task, False, caption)

    monkeypatch.setattr(figures, "save", keep)
    runs, evals = reg.runs_frame(), reg.evaluations_frame()
    figures.fig4_heatmaps(evals, tmp_path, runs=runs)
    figures.fig5_transfer(evals, tmp_path, runs=runs)
    for name in ("fig4", "fig5"):
        ax = drawn[name].axes[0]  # NR-PPO's panel
        assert ax.get_xlabel() == "training budget η" and ax.get_ylabel().startswith("evaluation budget")
        assert [t.get_text() for t in ax.get_xticklabels()] == ["0.05", "0.1"]
        assert [t.get_text() for t in ax.get_yticklabels()] == ["0.05", "0.1", "0.2"]
    def cell_texts(name):
        return {(round(t.get_position()[0]), round(t.get_position()[1])): t.get_text() for t in drawn[name].axes[0].texts}

    # fig4's cell at (x = training 0.1, y = evaluation 0.2): 1000 * 0.1 + 0.2 * 100
    assert cell_texts("fig4")[(1, 2)] == "120" and cell_texts("fig4")[(0, 1)] == "60"
    # fig5's: the obs return (500 - 100 * ev) against fig4's at the same numeric budget
    assert cell_texts("fig5")[(1, 2)] == f"{round(100 * (480 / 120 - 1)):+d}%"
    assert cell_texts("fig5")[(0, 0)] == f"{round(100 * (495 / 55 - 1)):+d}%"


def test_figure_4_says_why_a_panel_is_one_column_and_figure_8_shares_its_return_axis(tmp_path, monkeypatch):
    from asabench.report import figures

    drawn, captions = {}, {}

    def keep(fig, path, figure, task, caption, stamp=""):
        drawn[figure], captions[figure] = fig, caption
        return figures.FigureFile(path, figure, task, False, caption)

    monkeypatch.setattr(figures, "save", keep)
    for trained in ((0.05,), (0.05, 0.1)):
        reg = Registry(tmp_path / str(len(trained)))
        for train in trained:
            rid = _train(reg, PEND, "nr", train, 0.0, 0)
            for ev in (0.05, 0.1):
                _eval(reg, rid, PEND, "nr", 0, "co-trained", ev, 0.0, value=(700.0, 1.0))
        figures.fig4_heatmaps(reg.evaluations_frame(), tmp_path, runs=reg.runs_frame())
        one_column = "Each panel is one column: the registry holds runs of one training budget only" in captions["fig4"]
        assert one_column == (len(trained) == 1), captions["fig4"]
    # Figure 8: mass and damping panels on one return scale, though their returns differ.
    reg = Registry(tmp_path / "model")
    rid = _train(reg, PEND, "ppo", 0.0, 0.0, 0)
    for scale, value in ((0.5, 900.0), (2.0, 800.0)):
        _eval(reg, rid, PEND, "ppo", 0, "none", mass=scale, value=(value, 5.0))
        _eval(reg, rid, PEND, "ppo", 0, "none", damping=scale, value=(value - 500.0, 5.0))
    figures.fig8_model_change(reg.evaluations_frame(), tmp_path, tasks=[PEND], runs=reg.runs_frame())
    mass, damping = drawn["fig8"].axes[:2]
    assert mass.get_ylim() == damping.get_ylim()
