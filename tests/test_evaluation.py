"""vgaifoso_core/evaluation.py: what a finished run reports as its score."""

from __future__ import annotations


def test_the_reported_score_is_the_held_out_final_and_says_which_it_is():
    """Messages print `reported_score`: the held-out final where the summary has one, else the last
    periodic evaluation under that name; a non-finite score is no score."""
    from vgaifoso_core.evaluation import FINAL_EVAL_KEY, reported_score

    assert reported_score({"normalized_return": 0.606, FINAL_EVAL_KEY: {"normalized_return": 0.304}}) == (0.304, "held-out final")
    assert reported_score({"normalized_return": 0.606}) == (0.606, "last evaluation")
    assert reported_score({FINAL_EVAL_KEY: {"normalized_return": float("nan")}}) == (None, "held-out final")


def test_a_figure_prints_with_its_decimals_and_no_figure_as_a_dash():
    import numpy as np

    from vgaifoso_core.evaluation import figure_text

    assert (figure_text(0.30449), figure_text(-0.0556), figure_text(None)) == ("0.304", "-0.056", "-")
    assert (figure_text(2337.96, 1), figure_text(28.65, 0), figure_text(float("nan")), figure_text(np.float32("nan"), 2)) \
        == ("2338.0", "29", "-", "-")
