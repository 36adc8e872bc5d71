"""experiments/windows.py: a field's mean per window of updates, per method, checked by hand on hand-made run dirs."""

from test_experiments import markdown_rows, tool, write_run

ADAM, TRAC = {"optimizer": "adam"}, {"optimizer": "trac"}


def test_each_window_averages_the_runs_field_over_its_updates_then_over_seeds(tmp_path):
    runs = tmp_path / "runs"
    for seed in (1, 2):
        # entropy per update; a null (an update that did not log it) is left out of its window's mean.
        entropy = [1.0, 0.8, None, 0.2 * seed, 0.0, 0.0]
        write_run(runs, "CartPole-v1", ADAM, seed, [10] * 6, fields={"entropy": entropy})
        write_run(runs, "CartPole-v1", TRAC, seed, [20] * 6, scales=[0.01 * seed] * 6, fields={"entropy": [0.5] * 6})
    result = tool("windows.py", runs, "--metric", "entropy", "--metric", "scale", "--windows", "1-2,3-4,5-6")
    header, _ = markdown_rows(result.stdout, "### CartPole-v1")
    assert header == ["field", "updates 1-2", "updates 3-4", "updates 5-6"]
    body = result.stdout[result.stdout.index("|---") :].splitlines()[1:5]
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in body]
    # adam's updates 1-2: 0.9 at both seeds; 3-4: update 4 alone, 0.2 and 0.4 (standard error 0.1); 5-6: 0.
    assert rows[0] == ["adam", "entropy", "0.9 ± 0 (2)", "0.3 ± 0.1 (2)", "0 ± 0 (2)"]
    # adam never logs S (scale is null in all its rows): no row. trac's S: 0.01 and 0.02 in every window.
    assert rows[1] == ["trac", "entropy", "0.5 ± 0 (2)", "0.5 ± 0 (2)", "0.5 ± 0 (2)"]
    assert rows[2] == ["trac", "scale", "0.015 ± 0.005 (2)", "0.015 ± 0.005 (2)", "0.015 ± 0.005 (2)"]
    assert len([line for line in result.stdout.splitlines() if line.startswith("| adam")]) == 1
    # --methods keeps and orders; a window past the runs' end gives "–"; bad input is refused in one line.
    result = tool("windows.py", runs, "--methods", "trac", "--metric", "entropy", "--windows", "6-6,7-9")
    assert "| trac | entropy | 0.5 ± 0 (2) | – |" in result.stdout and "| adam" not in result.stdout
    for flags, message in (
        (["--metric", "entropy", "--windows", "3-2"], "--windows '3-2': write two update numbers"),
        (["--metric", "dormant", "--windows", "1-2"], "--metric 'dormant': no metrics row"),
        (["--metric", "entropy", "--methods", "mechanic", "--windows", "1-2"], "--methods 'mechanic': no runs of mechanic"),
    ):
        refused = tool("windows.py", runs, *flags, expect_rc=2)
        assert refused.stderr.startswith("error: " + message) and refused.stdout == "", refused.stderr
