"""Rough terrain in the MJX closed loop (sims/rough_terrain.py, issue 6 item 4).

Slow: the scenario compiles its own MJX program (a scene with a height field; about 3-5 min of
compile and run on the 2-core CPU for 3 seeds x 2 s).  The default suite covers the height
field in the closed loop through the terrain sweep of tests/test_sweep.py and its contacts
against MuJoCo C in tests/test_terrain.py.
"""

import json

import numpy as np
import pytest

import sims_scripts

_script = sims_scripts.load


@pytest.mark.slow
def test_rough_terrain_short(tmp_path):
    # Three seeds, 2.4 s at 0.3 m/s: the robot reaches the rough part (it starts 0.5 m ahead,
    # behind a 0.4 m ramp) and keeps walking on it.
    result = _script("rough_terrain").main(["--seeds", "3", "--seconds", "2.4",
                                            "--timing-ticks", "10", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "rough_terrain.json").read_text())
    assert saved["success"] == result["success"]
    assert (tmp_path / "rough_terrain.png").stat().st_size > 20_000
    assert result["checks"]["all_finite"]
    trials = result["trials"]
    assert set(trials) == {"0", "1", "2"}
    # Different seeds, different terrains (and the same statistics).
    ranges = {(t["terrain"]["height_min_m"], t["terrain"]["height_max_m"])
              for t in trials.values()}
    assert len(ranges) == 3
    for t in trials.values():
        assert 0.02 < t["terrain"]["height_rms_m"] < 0.04
        assert not t["fell"], t
        assert t["distance_x_m"] > 0.3
    s = result["success"]
    assert s["n"] == 3 and s["ci95"][0] <= s["rate"] <= s["ci95"][1]
    assert np.isclose(result["scenario"]["commanded_distance_m"], 0.3 * (2.4 - 0.2))
    # The real-time replay reproduces the first seed's plans (its own map, held footholds).
    assert result["realtime"]["ticks_timed"] == 10
    assert result["realtime"]["max_u0_deviation_N"] < 1e-6
