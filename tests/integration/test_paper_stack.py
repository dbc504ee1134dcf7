"""`spider-gcs paper` through the real lockstep stack agrees with the in-process runner.

One case (the 1.5 m altitude step, both switching variants, three controllers: six flights of
separate SITL and autopilot processes) keeps the test short; `spider-gcs paper --out DIR` runs
every case the same way.
"""
import json

from gcs import cli
from gcs.telemetry import logfile


def test_paper_case_through_the_stack_matches_in_process(tmp_path, instance, capsys):
    out = tmp_path / "paper"
    rc = cli.main(["paper", "--cases", "altitude_step", "--no-progress", "--out", str(out),
                   "--instance", str(instance)])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "stack vs in-process: largest relative difference" in printed
    meta = json.loads((out / "results.json").read_text())["meta"]
    cmp_ = meta["stack_vs_inprocess"]
    assert cmp_["largest_relative_difference"] <= 1e-3, cmp_
    assert not meta["in_process"]
    captures = meta["captures"]
    assert len(captures) == 6
    for path, c in captures.items():
        assert c["complete"] and c["lost"] == 0, (path, c)
        assert logfile.check(path)["finalised"]
    results = json.loads((out / "results.json").read_text())
    for variant in ("boundary_layer", "sgn"):
        ms = results["altitude_step"][variant]
        assert ms["masmc"]["ISE"] < ms["smc"]["ISE"] < ms["pid"]["ISE"]
