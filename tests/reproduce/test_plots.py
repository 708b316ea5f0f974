"""Tables and figures of the reports (dial_trl/reproduce/plots.py)."""

from dial_trl.reproduce.plots import markdown_table, mean_spread, plot_curves


def test_mean_spread_is_the_population_std_and_markdown_tables_by_hand(tmp_path):
    assert mean_spread([1.0, 3.0]) == "2.000 ± 1.000"  # population std of 1 and 3
    assert mean_spread([2.5]) == "2.500" and mean_spread([]) == "n/a" and mean_spread([float("nan"), 1.0]) == "1.000"
    assert markdown_table(["a", "b"], [[1, "x"]]) == "| a | b |\n|---|---|\n| 1 | x |"
    plot_curves({"run": ([0, 1, 2], [1.0, 2.0, 1.5])}, tmp_path / "c.png", "RFS", "title")
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
