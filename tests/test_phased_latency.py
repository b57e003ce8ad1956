"""benchmarks.experiments.phased_latency end to end on this machine (slow: it compiles the closed
loop and both controllers): every block runs its variant, every tick succeeds, and the JSON holds
what the README's tables are made from."""
import json

import pytest


@pytest.mark.slow
def test_phased_latency_runs_every_variant(tmp_path):
    from benchmarks.experiments import phased_latency

    path = tmp_path / "phased.json"
    out = phased_latency.main(["phased_latency", "auto", "7", str(path), "0.5"])
    assert json.loads(path.read_text())["blocks"] == json.loads(json.dumps(out["blocks"]))
    variants = [(b["variant"], b["state_transfer"]) for b in out["blocks"]]
    expected = [(v, t) for t in ("program", "in_place") for v in ("one_program", "phased")]
    assert variants == expected * 2 and out["order"] == "interleaved"
    # no card here: no clock samples
    assert all(b["gpu"] is None for b in out["blocks"])
    assert out["periods_s"] == [0.0005] and {b["period_s"] for b in out["blocks"]} == {0.0005}
    for block in out["blocks"]:
        # The loop's 5 warm-up states come first (dropped from the block's figures).
        assert len(block["tick_us"]) == 7 + 5 and set(block["status"]) == {0}
        assert 0.0 < block["min_us"] <= block["median_us"] <= block["p90_us"]
        assert (len(block["prepare_us"]) == 12) == (block["variant"] == "phased")
    # The same recorded states: every variant takes the same QP iterations at every tick, except
    # that the phased controller's references start from the predicted state (equal here on the
    # first tick, and within one iteration on the others).
    first = out["blocks"][0]["iterations"]
    for block in out["blocks"]:
        assert block["iterations"][0] == first[0]
        assert all(abs(a - b) <= 1 for a, b in zip(block["iterations"], first))
    # Both phases in one executable (benchmarks.experiments.merged_phases): the same ticks.
    merged = phased_latency.main(["phased_latency", "auto", "7", "", "0", "in_place", "grouped",
                                  "phased,phased_merged"])
    assert [b["variant"] for b in merged["blocks"]] == ["phased"] * 2 + ["phased_merged"] * 2
    assert len({tuple(b["iterations"]) for b in merged["blocks"]}) == 1
    # On a period, prepared just before each state (the constructor prepared the first).
    late = phased_latency.main(["phased_latency", "auto", "7", "", "0.5", "in_place", "interleaved",
                                "phased", "spin", "before"])
    assert late["prepare"] == "before" and late["wait"] == "spin"
    for block in late["blocks"]:
        assert block["prepare_us"][0] == 0.0 and min(block["prepare_us"][1:]) > 0.0
        assert block["iterations"] == merged["blocks"][0]["iterations"]
    grouped = phased_latency._order(["A", "B"], "grouped")
    assert grouped == ["A", "A", "B", "B"]
    with pytest.raises(ValueError, match="ORDER"):
        phased_latency._order(["A"], "shuffled")


@pytest.mark.parametrize("argv, match", [
    (["0", "in_place", "interleaved", "phased", "nap"], "WAIT"),
    (["0", "in_place", "interleaved", "phased", "sleep", "during"], "PREPARE"),
    (["0", "in_place", "interleaved", "phased_twice"], "KINDS"),
])
def test_bad_arguments_are_refused_before_any_run(argv, match):
    from benchmarks.experiments import phased_latency

    with pytest.raises(ValueError, match=match):
        phased_latency.main(["phased_latency", "auto", "7", "", *argv])


def test_gpu_sampler_summarises_a_block_span():
    from benchmarks.experiments import phased_latency

    sampler = phased_latency._GpuSampler()  # no card here: samples nothing
    assert sampler.summary(0.0, 1e9) is None
    row = lambda sm, state: [str(sm), "2619", state, "[N/A]", "3", "40"]  # noqa: E731
    sampler.samples = [(1.0, row(1980, "P0")), (2.0, row(1200, "P2")), (3.0, row(1400, "P2")),
                       (9.0, row(345, "P8")), (2.5, ["1980"])]  # a cut line is skipped
    s = sampler.summary(0.5, 3.5)
    assert s["samples"] == 3 and s["clocks.sm"] == 1400.0 and s["pstate"] == "P2"
    assert s["power.draw"] == "[N/A]" and s["temperature.gpu"] == 40.0
    sampler.close()
