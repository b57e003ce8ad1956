"""Short versions of the sims/ scenario scripts (slow: each compiles its own MJX program)."""

import pytest

import sims_scripts

_script = sims_scripts.load


@pytest.mark.slow
def test_pallet_climb_short(tmp_path):
    # 8 s at 0.1 m/s: onto a 13-17 cm pallet; the trunk pitches nose up while climbing; the
    # conventional NMPC without mobility (level and height tracking) stays level (Fig. 8).
    result = _script("pallet_crossing").main(
        ["--pallets", "1", "--trials", "1", "--speeds", "0.1", "--seconds", "8",
         "--mobility-off", "--out", str(tmp_path)])
    trial = result["trials"]["v0.1_layout0"]
    assert not trial["fell"]
    assert trial["pitch_range_deg"][0] < -5.0
    assert result["checks"]["planned_touchdowns_off_edges"]
    level = result["mobility_off"]
    assert not level["fell"] and max(map(abs, level["pitch_range_deg"])) < 3.0
    assert result["checks"]["level_base_with_mobility_off"]
    assert (tmp_path / "pallet_crossing.png").exists()
    assert (tmp_path / "pallet_mobility_on_off.png").exists()


@pytest.mark.slow
def test_push_short(tmp_path):
    # Fig. 12 at 100 N (pushed for 1 s from 1 s): both keep walking, R_z / 100 has the smaller
    # ZMP margin.
    result = _script("push").main(["--force", "100", "--start", "1.0", "--seconds", "2.5",
                                   "--out", str(tmp_path)])
    assert result["checks"] == {"paper_weights_keep_walking": True,
                                "rz_over_100_has_smaller_margin": True}
    assert result["realtime"]["max_u0_deviation_N"] < 1e-6  # the replay is the logged loop


@pytest.mark.slow
def test_omni_walk_short(tmp_path):
    result = _script("omni_walk").main(["--segment", "1.5", "--out", str(tmp_path)])
    assert result["checks"]["no_fall"] and result["checks"]["actual_follows_planned"]
    assert result["realtime"]["max_u0_deviation_N"] < 1e-6  # the replay is the logged loop


@pytest.mark.slow
def test_replanning_short(tmp_path):
    result = _script("replanning").main(["--seconds", "3", "--out", str(tmp_path)])
    assert result["checks"]["walks_at_25Hz"]
    assert result["rates"]["0.8Hz"]["replan_every_ticks"] == 31


@pytest.mark.slow
def test_chimney_short(tmp_path):
    # 8 s at 0.08 m/s into the default chimney: the LF foot reaches the wall; with the
    # robustness cost its planned and WBC forces stay inside the wall's friction pyramid.
    result = _script("chimney").main(["--seconds", "8", "--speed", "0.08", "--no-timing",
                                      "--out", str(tmp_path)])
    on = result["trials"]["robustness_on"]
    assert not on["fell"] and on["lf_samples_on_wall"] > 0
    assert result["checks"]["enters_without_fall_with_robustness"]
    assert result["checks"]["lf_inside_cone_planned"] and result["checks"]["lf_inside_cone_wbc"]
    assert (tmp_path / "chimney_grf.png").exists()


@pytest.mark.slow
def test_moved_pallet_short(tmp_path):
    # The pallet is pushed in front of the robot at 1 s; at 0.1 m/s a front foot is on it
    # within 5 s, after the plan pitched up.
    result = _script("moved_pallet").main(
        ["--speed", "0.1", "--seconds", "5", "--move-at", "0.5", "--move-for", "0.5",
         "--rear", "0.55", "--out", str(tmp_path)])
    assert result["checks"]["no_fall"] and result["checks"]["front_foot_lands_on_pallet"]
    assert result["checks"]["plan_pitches_up_before_touchdown"]
    assert result["realtime"]["max_u0_deviation_N"] < 1e-6
