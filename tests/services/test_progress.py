"""Progress as the load fraction, with records, cut-backs and the time left beside it.

A 2-step neo-Hookean biaxial whose Newton may take 2 iterations to 1e-12 cuts its steps back
(12 records, 7 cut-backs): counted in records it showed "2/2, 100 %" at an eighth of its load.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from api.models import run_out
from services import fe2
from services.protocol import RunInfo
from services.store import RunStore


def cutting_back_spec() -> dict:
    with open(Path(__file__).resolve().parents[2] / "scenes" / "biaxial-smooth-small.toml", "rb") as fh:
        spec = tomllib.load(fh)
    spec["material"]["kind"] = "neo-hookean"
    spec["loading"]["steps"] = 2
    spec["loading"]["strain"] = 0.3
    spec["solver"] = {**spec.get("solver", {}), "max_iter": 2, "tol": 1e-12, "floor_tol": 1e-12}
    return spec


def test_the_time_left_is_the_recent_rate_of_load():
    assert fe2.eta_seconds([]) is None and fe2.eta_seconds([(0.0, 0.0)]) is None
    assert fe2.eta_seconds([(0.0, 0.1), (10.0, 0.2)]) == pytest.approx(80.0)  # 0.8 left at 0.01 / s
    assert fe2.eta_seconds([(0.0, 0.1), (5.0, 0.1), (10.0, 0.6)]) == pytest.approx(8.0)  # first to last
    assert fe2.eta_seconds([(0.0, 0.5), (10.0, 0.5)]) is None  # no progress: no estimate
    assert fe2.eta_seconds([(0.0, 0.5), (10.0, 1.0)]) == 0.0


def test_progress_is_the_load_fraction_with_records_and_cutbacks_beside_it(tmp_path):
    spec = cutting_back_spec()
    store = RunStore(tmp_path / "store")
    reports = []

    def progress(p):
        if p.newton_iteration == 0 and p.step > 0:  # a committed record
            reports.append((p.step, p.load_factor, p.strain, p.cutbacks, p.eta_s))

    doc = fe2.run_scene(spec, store, "cutting-back", progress=progress)
    assert doc["status"] == "finished"
    lam = store.history("cutting-back", "load_factor")
    cut = np.cumsum(store.history("cutting-back", "cutbacks"))
    assert cut[-1] > 0 and lam.size - 1 > spec["loading"]["steps"]  # cut back: more records than steps
    for step, lf, strain, cutbacks, eta in reports:
        assert lf == lam[step] and strain == pytest.approx(lf * 0.3) and cutbacks == cut[step]
        assert eta is None or eta >= 0.0
    # the records passed the planned steps long before the load did
    step, lf = next((s, lf) for s, lf, *_ in reports if s >= spec["loading"]["steps"])
    assert lf < 0.5
    a = store.run_attrs("cutting-back")
    assert a["cutbacks"] == cut[-1] and a["strain"] == pytest.approx(0.3)


def test_the_rest_progress_is_the_load_fraction_not_the_records():
    running = RunInfo(id="r", name="r", scene="biaxial", status="running", step=20, steps=20, load_factor=0.51)
    out = run_out(running)
    assert out.progress == pytest.approx(0.51)  # records said 20/20 = 100 %
    assert run_out(RunInfo(id="r", name="r", scene="biaxial", status="finished", load_factor=1.0)).progress == 1.0
    failed = RunInfo(id="r", name="r", scene="biaxial", status="failed", step=30, steps=20, load_factor=0.4)
    assert run_out(failed).progress == pytest.approx(0.4)


def test_the_manager_reports_strain_cutbacks_and_time_left(tmp_path):
    from services.manager import RunManager

    m = RunManager(None, str(tmp_path / "store"))
    try:
        rid = m.submit(cutting_back_spec())
        info = m.wait(rid, 120)
        assert info.status == "finished" and info.load_factor == 1.0
        assert info.strain == pytest.approx(0.3) and info.cutbacks > 0 and info.eta_s is None
    finally:
        m.close()


def test_the_command_line_bar_shows_the_load_with_the_figures_beside_it():
    from api.commands.run import progress_text

    p = fe2.Progress(step=12, steps=2, load_factor=0.5, strain=0.15, cutbacks=7, eta_s=3725.0, newton_iteration=1)
    text = progress_text(p)
    assert "strain 0.15" in text and "12 rec" in text and "7 cutbacks" in text and "~1:02:05 left" in text
