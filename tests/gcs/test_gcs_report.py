"""The flight report (gcs.report, gcs.plots) on a real lockstep run of the paper's mission."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import PAPER, ROOT

from gcs import plots
from gcs.report import (
    DISTANCE_PNG,
    POTENTIAL_PNG,
    TRAJECTORIES_PNG,
    ReportError,
    add_arguments,
    load_run,
    main,
    make_report,
)
from onboard.mission import load
from sitl.sim import SimConfig, simulate

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
N = 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One paper flight: the record (ENU truth without a geodetic round trip) and its directory."""
    rec = simulate(load(PAPER), SimConfig(n=N))
    d = tmp_path_factory.mktemp("paper_run")
    rep = rec.write(d)
    assert rep["completed"], rep["transitions"]  # everything below assumes a full flight
    text = make_report(d)
    return rec, d, rep, text


@pytest.fixture(scope="module")
def data(run):
    return load_run(run[1])


def _copy_run(src: Path, dst: Path) -> Path:
    for name in ("report.json", "truth.csv", "ticks.csv"):
        shutil.copy(src / name, dst / name)
    return dst


def _lines(fig, prefix: str) -> list:
    return [ln for ax in fig.axes for ln in ax.lines if (ln.get_gid() or "").startswith(prefix)]


def _one(fig, gid: str):
    found = [ln for ax in fig.axes for ln in ax.lines if ln.get_gid() == gid]
    assert len(found) == 1, gid
    return found[0]


def _phase_entered(rep: dict, sysid: int, phase: int) -> float:
    agent = next(a for a in rep["agents"] if a["sysid"] == sysid)
    return next(t for p, t in agent["phases"] if p == phase)


# ------------------------------------------------------------------------------------ files
def test_make_report_writes_three_pngs_and_the_summary(run):
    _, d, _, text = run
    for name in (TRAJECTORIES_PNG, DISTANCE_PNG, POTENTIAL_PNG):
        blob = (d / name).read_bytes()
        assert blob[:8] == PNG_SIGNATURE, name
        assert len(blob) > 20_000, (name, len(blob))  # a blank canvas of this size is ~5 KB
    assert (d / "summary.txt").read_text() == text


# ------------------------------------------------------------------------------------ Fig. 6
def test_trajectories_one_track_per_uav_and_the_mission_geometry(run, data):
    rec, _, rep, _ = run
    fig = plots.trajectories_figure(data)
    geo = rep["geometry"]
    assert len(_lines(fig, "track-")) == N
    wp = _one(fig, "waypoint")
    np.testing.assert_allclose(np.column_stack(wp.get_data()), np.array(geo["waypoints"]))
    texts = {t.get_text() for t in fig.axes[0].texts}
    assert {f"WP{i}" for i in range(len(geo["waypoints"]) + 1)} <= texts
    circle = np.column_stack(_one(fig, "waiting-circle").get_data())
    np.testing.assert_allclose(np.hypot(*(circle - geo["beacon"]).T), geo["R0"])
    assert len(_one(fig, "vl").get_xdata()) > 100

    # Tracks are in the ENU frame: the truth.csv lat/lon converted back match the simulator's own
    # ENU positions, and every phase change is marked where the aircraft was at that moment.
    t_truth, P = rec.positions()
    for k, s in enumerate(geo["sysids"]):
        track = np.column_stack(_one(fig, f"track-{s}").get_data())
        alive = P[:, k, 3] > 0.5
        np.testing.assert_allclose(track, P[alive, k, :2], atol=0.05)
        marks = np.column_stack(_one(fig, f"phase-mark-{s}").get_data())
        hist = next(a["phases"] for a in rep["agents"] if a["sysid"] == s)
        assert len(marks) == len(hist)
        for (_, t), xy in zip(hist, marks, strict=True):
            i = int(np.argmin(np.abs(t_truth - t)))
            assert np.hypot(*(xy - P[i, k, :2])) < 0.05


# ------------------------------------------------------------------------------------ Fig. 7
def test_distance_to_vl_is_from_truth_and_settles_on_r0_in_phase_4(run, data):
    rec, _, rep, _ = run
    fig = plots.distance_figure(data)
    r0 = rep["geometry"]["r0"]
    t4 = rep["transitions"]["4"]
    assert len(_lines(fig, "real-")) == N and len(_lines(fig, "desired-")) == N
    assert len(_lines(fig, "transition-")) == N * len(rep["transitions"])

    t_truth, P = rec.positions()
    ticks = np.array([row[:2] + row[10:12] for row in rec.ticks])  # t, sysid, vl_x, vl_y
    for k, s in enumerate(rep["geometry"]["sysids"]):
        t, d = _one(fig, f"real-{s}").get_data()
        late = t >= t4 + 30.0
        assert late.sum() > 500
        err = np.abs(d[late] - r0)
        assert np.median(err) < 1.0 and err.max() < 3.0, (s, np.median(err), err.max())
        td, desired = _one(fig, f"desired-{s}").get_data()
        np.testing.assert_allclose(desired[td >= t4], r0)

        # Independently: true ENU position minus the VL this agent computed, at the same instants.
        mine = ticks[(ticks[:, 1] == s) & (ticks[:, 0] >= t4)][::200]
        for tt, _, vx, vy in mine:
            i = int(np.argmin(np.abs(t_truth - tt)))
            j = int(np.argmin(np.abs(t - tt)))
            assert abs(t_truth[i] - tt) < 1e-6 and abs(t[j] - tt) < 1e-6
            assert abs(d[j] - np.hypot(P[i, k, 0] - vx, P[i, k, 1] - vy)) < 0.05


# ------------------------------------------------------------------------------------ Fig. 8
def test_potential_reaches_its_minimum_at_the_end_of_phase_3(run, data):
    _, _, rep, _ = run
    fig = plots.potential_figure(data)
    assert len(_lines(fig, "potential-")) == N
    (u3,) = {ln.get_ydata()[0] for ln in _lines(fig, "ustar-3")}  # N = 3 throughout phase 3: one U*
    assert u3 == pytest.approx(rep["potential"]["3"]["minimum"], abs=1e-8)
    last = []
    for s in rep["geometry"]["sysids"]:
        t, u = _one(fig, f"potential-{s}").get_data()
        in3 = (t >= _phase_entered(rep, s, 3)) & (t < _phase_entered(rep, s, 4))
        last.append(u[in3][-1])
    assert all(0.0 <= v - u3 < 0.01 for v in last), (last, u3)
    # report.json's "final" is the last phase-3 tick of the team: one of these curves ends on it.
    assert min(abs(v - rep["potential"]["3"]["final"]) for v in last) < 1e-9
    # Phase 2 (synchronisation, M = 1): U* = -N/2.
    (u2,) = {ln.get_ydata()[0] for ln in _lines(fig, "ustar-2")}
    assert u2 == pytest.approx(-N / 2)


# ------------------------------------------------------------------------------------ summary
def test_summary_states_the_reports_numbers(run):
    _, _, rep, text = run
    f = rep["formation"]
    assert f"p95 {f['pair_error_m']['p95']:.2f} m" in text
    assert f"max {f['radius_error_m']['max']:.2f} m" in text
    assert "mission COMPLETED" in text and f"{rep['sim_s']:.1f} s simulated" in text
    for p, t in rep["transitions"].items():
        assert f"{p} " in text and f"at {t:.1f} s" in text
    sep, safety = rep["min_separation_m"], rep["geometry"]["safety_m"]
    assert f"min separation {sep:.1f} m vs safety {safety:.1f} m: {'PASS' if sep >= safety else 'FAIL'}" in text
    assert f"events: {len(rep['events'])}" in text
    assert f"rejected messages: {sum(rep['rejected'].values())}" in text


def test_summary_fails_a_separation_below_safety(run, tmp_path):
    d = _copy_run(run[1], tmp_path)
    rep = json.loads((d / "report.json").read_text())
    rep["geometry"]["safety_m"] = rep["min_separation_m"] + 1.0
    (d / "report.json").write_text(json.dumps(rep))
    from gcs.report import summary_text

    assert ": FAIL" in summary_text(load_run(d))


# ------------------------------------------------------------------------------------ robustness
def test_unsorted_ticks_with_gaps_and_a_torn_last_line_give_the_same_figures(run, data, tmp_path):
    """What the demo hands over: ticks merged from several daemons' logs."""
    d = _copy_run(run[1], tmp_path)
    header, *rows = (d / "ticks.csv").read_text().splitlines()
    rng = np.random.default_rng(7)
    keep = [rows[i] for i in rng.permutation(len(rows)) if rng.random() > 0.1]
    keep[5] = ",".join(c if j != 14 else "" for j, c in enumerate(keep[5].split(",")))  # empty potential
    (d / "ticks.csv").write_text("\n".join([header, *keep, keep[0][:20]]) + "\n")
    messy = load_run(d)
    assert np.all(np.diff(messy.ticks_of(1)["t"]) >= 0)
    t4 = data.transitions[4]
    for s in data.sysids:
        t_ref, d_ref = plots.distance_to_vl(data, s)
        t_got, d_got = plots.distance_to_vl(messy, s)
        np.testing.assert_array_equal(t_got, t_ref)
        # From phase 4 on; the last second is left out, where dropping the final ticks leaves
        # nothing after the last truth samples to interpolate the VL to.
        late = (t_ref >= t4) & (t_ref <= t_ref[-1] - 1.0)
        assert np.nanmax(np.abs(d_got[late] - d_ref[late])) < 0.5
    make_report(d)
    assert (d / POTENTIAL_PNG).read_bytes()[:8] == PNG_SIGNATURE


def test_header_only_ticks_still_plot_the_tracks(run, tmp_path):
    d = _copy_run(run[1], tmp_path)
    (d / "ticks.csv").write_text((d / "ticks.csv").read_text().splitlines()[0] + "\n")
    text = make_report(d)
    assert "mission COMPLETED" in text
    for name in (TRAJECTORIES_PNG, DISTANCE_PNG, POTENTIAL_PNG):
        assert (d / name).read_bytes()[:8] == PNG_SIGNATURE
    data = load_run(d)
    assert len(_lines(plots.trajectories_figure(data), "track-")) == N
    assert _lines(plots.trajectories_figure(data), "vl") == []
    assert _lines(plots.potential_figure(data), "potential-") == []


def test_header_only_truth_and_ticks_still_plot(run, tmp_path):
    d = _copy_run(run[1], tmp_path)
    for name in ("truth.csv", "ticks.csv"):
        (d / name).write_text((d / name).read_text().splitlines()[0] + "\n")
    make_report(d)
    for name in (TRAJECTORIES_PNG, DISTANCE_PNG, POTENTIAL_PNG):
        assert (d / name).read_bytes()[:8] == PNG_SIGNATURE
    assert _lines(plots.trajectories_figure(load_run(d)), "track-") == []


# ------------------------------------------------------------------------------------ CLI
def _args(d: Path) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args([str(d)])


def test_main_prints_the_summary_and_the_files(run, tmp_path, capsys):
    d = _copy_run(run[1], tmp_path)
    assert main(_args(d)) == 0
    out = capsys.readouterr().out
    assert "mission COMPLETED" in out
    for name in (TRAJECTORIES_PNG, DISTANCE_PNG, POTENTIAL_PNG, "summary.txt"):
        assert f"wrote {d / name}" in out


def _break(d: Path, how: str) -> str:
    """Spoil the run directory ``d``; return the file name the error must mention."""
    if how == "no-dir":
        shutil.rmtree(d)
        return d.name
    if how == "no-report":
        (d / "report.json").unlink()
        return "report.json"
    if how == "bad-json":
        (d / "report.json").write_text('{"n": 3, "geometry": ')
        return "report.json"
    if how == "no-origin":
        rep = json.loads((d / "report.json").read_text())
        del rep["geometry"]["origin"]
        (d / "report.json").write_text(json.dumps(rep))
        return "report.json"
    if how == "bad-csv-value":
        lines = (d / "ticks.csv").read_text().splitlines()
        lines[3] = lines[3].replace(",", ",oops", 1)
        (d / "ticks.csv").write_text("\n".join(lines) + "\n")
        return "ticks.csv"
    if how == "bad-csv-header":
        (d / "truth.csv").write_text("time,who,where\n1,2,3\n")
        return "truth.csv"
    if how == "no-truth":
        (d / "truth.csv").unlink()
        return "truth.csv"
    raise AssertionError(how)


@pytest.mark.parametrize("how", ["no-dir", "no-report", "bad-json", "no-origin", "bad-csv-value",
                                 "bad-csv-header", "no-truth"])
def test_bad_directory_is_one_line_and_status_2(run, tmp_path, capsys, how):
    d = tmp_path / "run"
    d.mkdir()
    _copy_run(run[1], d)
    culprit = _break(d, how)
    with pytest.raises(ReportError, match=culprit):
        make_report(d)
    capsys.readouterr()
    assert main(_args(d)) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and culprit in err and "Traceback" not in err, err


def test_python_dash_m_on_a_bad_directory(tmp_path):
    r = subprocess.run([sys.executable, "-m", "gcs.report", str(tmp_path / "nowhere")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "nowhere: no such directory" in r.stderr


def test_gcs_report_imports_neither_onboard_nor_sitl():
    code = ("import sys, gcs.report, gcs.plots; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('onboard', 'sitl')); "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
