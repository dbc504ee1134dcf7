"""`spider-gcs paper --in-process`: tables, results and figures, and the command line's usage errors."""

import contextlib
import io
import json
import math

import pytest

from gcs import cli
from gcs.experiments import CONTROLLERS, paper_experiments
from gcs.paper import FIGURE_FILES, TABLES, paper_inconsistencies, ranking, ranking_str


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = cli.main(["paper", "--in-process", "--no-progress", "--out", str(out)])
    return rc, out, printed.getvalue()


def test_paper_exit_code_and_printed_tables(paper_run):
    rc, out, printed = paper_run
    assert rc == 0
    assert (out / "tables.md").read_text() in printed


def test_tables_md_has_the_three_tables(paper_run):
    _, out, _ = paper_run
    md = (out / "tables.md").read_text()
    for title in ("Table 2. Performance indexes of altitude control",
                  "Table 3. Performance indexes of trajectory control",
                  "Table 4. Performance indexes of robustness validation"):
        assert f"## {title}" in md
    # every cell shows the paper's value beside ours, e.g. Table 3's MASMC ISE
    assert "(4.091)" in md and "(1032)" in md and "(22.2)" in md
    assert md.count("Our ordering vs the paper's:") == 3


def test_results_json_has_every_flight_with_finite_ise(paper_run):
    _, out, _ = paper_run
    results = json.loads((out / "results.json").read_text())
    assert results["meta"]["wall_s"]["total"] > 0
    for exp in paper_experiments():
        for variant in exp.variants:
            for controller in CONTROLLERS:
                m = results[exp.name][variant][controller]
                assert m["ISE"] is not None and math.isfinite(m["ISE"]), (exp.name, variant, controller)
                assert results["meta"]["flight"][exp.name][variant][controller]["completed"]


def test_every_figure_exists_and_is_a_png(paper_run):
    _, out, _ = paper_run
    for name in FIGURE_FILES:
        path = out / name
        assert path.is_file(), name
        data = path.read_bytes()
        assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n", name


def test_paper_ordering_notes_come_from_the_numbers():
    rows = {(t.title.split(".")[0], r.label): r for t in TABLES for r in t.rows}
    # the paper's Table 3: PID beats SMC on IAE and ITAE, not on ISE
    assert paper_inconsistencies(rows["Table 3", "ISE [m² s]"]) == []
    assert paper_inconsistencies(rows["Table 3", "IAE [m s]"]) == ["PID beats SMC (17.85 < 17.97)"]
    assert ranking_str(ranking({"masmc": 1.0, "smc": 1.0, "pid": float("nan")})) == "MASMC = SMC < PID"


def test_wrong_flag_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["paper", "--in-process", "--out", "x", "--no-such-flag"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --no-such-flag" in capsys.readouterr().err


def test_missing_subcommand_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        cli.main([])
    assert exc.value.code == 2
