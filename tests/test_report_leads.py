"""The report leads with what it can decide (issue 29, finding 7): before any effect, the
summary says what the seed count can and cannot decide (each test's smallest p against Holm's
strictest threshold); a partial report says so at the top; no empty "Error rates" heading;
figure titles fit their figure."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from experiment.report import figures  # noqa: E402
from experiment.analysis.claims import ALPHA  # noqa: E402
from experiment.analysis.paired import (  # noqa: E402
    group_difference, mean_difference, permutation_floor, sign_flip_floor,
)
from experiment.report.write import write_report  # noqa: E402
from experiment.report.tables import seeds_needed  # noqa: E402
from tests.test_report import FAST, NUMBERS_ONLY, make_experiment  # noqa: E402


@pytest.mark.parametrize("seeds", [2, 3, 5, 9])
def test_a_tests_floor_is_the_smallest_p_it_gives(seeds: int) -> None:
    """The floor is reached by the most extreme data (every seed the same way) and no data go
    below it: the exact sign-flip test at every seed count, the sampled permutation about."""
    rng = np.random.default_rng(0)
    extreme = np.arange(1.0, seeds + 1.0)
    flip = mean_difference(extreme, np.zeros(seeds), rng)
    assert flip.p_floor == sign_flip_floor(seeds) == 2.0 ** (1 - seeds)
    assert flip.p == pytest.approx(flip.p_floor)
    for _ in range(20):
        assert mean_difference(rng.normal(size=seeds), np.zeros(seeds), rng).p >= flip.p_floor
    group = np.tile(extreme, (4, 1)) + 10.0  # four configurations far above the fifth
    perm = group_difference(group, extreme, rng)
    assert perm.p_floor == permutation_floor(5, seeds)
    assert perm.p == pytest.approx(perm.p_floor, rel=0.5, abs=3.0 / 4097)


def test_seeds_needed_is_the_first_count_past_holms_threshold() -> None:
    for family in (1, 4, 10, 20):
        n = seeds_needed(family)
        assert sign_flip_floor(n) < ALPHA / family <= sign_flip_floor(n - 1)
    assert seeds_needed(10) == 9


def _paragraph(report: str) -> str:
    return report.split("## In one paragraph")[1].split("## The experts")[0]


def test_two_seeds_say_they_decide_no_direction_before_any_effect(tmp_path) -> None:
    exp = make_experiment(tmp_path, FAST, seeds=(0, 1))
    report = write_report(exp, **NUMBERS_ONLY).read_text()
    paragraph = _paragraph(report)
    lead = paragraph.index("what 2 seeds can decide")
    assert lead < paragraph.index("[")  # before the first interval
    assert "No direction" in paragraph and "0.05/10 = 0.005" in paragraph
    assert "0.5 for the sign-flip tests" in paragraph
    assert "9 seeds" in paragraph
    assert "partial" not in report.split("## How the verdicts")[0].lower()


def test_enough_seeds_say_what_a_verdict_means(tmp_path) -> None:
    exp = make_experiment(tmp_path, FAST)  # 10 seeds: 2/1024 is below 0.05/10
    paragraph = _paragraph(write_report(exp, **NUMBERS_ONLY).read_text())
    assert "what 10 seeds can decide.** A direction" in paragraph
    assert "not evidence of no difference" in paragraph


def test_a_partial_report_says_so_first_and_has_no_empty_heading(tmp_path) -> None:
    exp = make_experiment(tmp_path, FAST, seeds=(0, 1))
    for run in (exp / "runs" / "target").glob("*/seed_1/episodes.jsonl"):
        run.unlink()  # one seed left: nothing paired
    report = write_report(exp, **NUMBERS_ONLY).read_text()
    top = report.split("## How the verdicts")[0]
    assert "**A partial report: 6 run(s) skipped, 6 read**" in top
    assert "### Error rates" not in report
    assert "Error rates.** Not simulated" in report
    paragraph = _paragraph(report)
    assert paragraph.index("what 1 seed can decide.** Nothing") < paragraph.index("[")
    assert "## Missing runs" in report  # still listed at the end


def test_a_title_wider_than_its_figure_is_wrapped_to_fit() -> None:
    fig, ax = plt.subplots(figsize=(5.8, 3.9))  # Fig. 7 with one transfer panel
    fig.suptitle("Fig. 7 — learning curves of every seed, per transfer period (target task)",
                 fontsize=12)
    ax.set_title("a title as long as this one does not fit one panel of a narrow figure, nor "
                 "the figure itself, at this size of font",
                 fontsize=11)
    figures.fit_titles(fig)
    fig.tight_layout()
    renderer = fig.canvas.get_renderer()
    for text in (fig._suptitle, ax.title):
        box = text.get_window_extent(renderer)
        assert box.x0 >= 0 and box.x1 <= fig.bbox.width, text.get_text()
        assert "\n" in text.get_text()
    short = plt.figure(figsize=(13, 5))
    short.suptitle("Fig. 6 — short")
    figures.fit_titles(short)
    assert short._suptitle.get_text() == "Fig. 6 — short"
    plt.close("all")


def _plateau_verdicts(report: str) -> tuple[list[str], list[str]]:
    """The answer's plateau verdicts and the student table's last column, arm by arm."""
    line = next(x for x in report.splitlines() if "**Plateau**" in x)
    answer = [part.strip().rstrip(".") for part in line.split("points): ")[1].split(", ")]
    table = report.split("### The student alone")[1].split("**Primary")[0]
    rows = [r for r in table.splitlines() if r.startswith("| ") and not r.startswith("| arm ")
            and "pts" in r]
    return answer, [f"{r.split(' | ')[0][2:]} {r.rstrip(' |').split(': ')[-1]}" for r in rows]


def test_the_answers_plateau_line_is_the_tables_verdict(tmp_path) -> None:
    """The plateau line of the answer is read from the table's own tests (one computation):
    the same verdict, arm by arm."""
    report = write_report(make_experiment(tmp_path, FAST, seeds=(0, 1, 2)),
                          **NUMBERS_ONLY).read_text()
    answer, table = _plateau_verdicts(report)
    assert len(answer) == len(table) == 6
    assert answer == table


def test_the_answer_states_the_change_test_it_is_given() -> None:
    """answer_lines takes each arm's change test rather than drawing its own: a falling change
    and a rising one are said so."""
    from experiment.analysis.student import ArmOutcomes, StudentOutcomes
    from experiment.report.student_text import answer_lines

    def arm(name: str) -> ArmOutcomes:
        z = np.zeros(4)
        return ArmOutcomes(name, name, (0, 1, 2, 3), z + 0.9, z + 0.9, z + 0.5,
                           np.zeros(4, bool), z, np.zeros(4, bool), z, z)

    o = StudentOutcomes("crowd", 0, 5, {"a": arm("a"), "b": arm("b")}, {}, ())
    rng = np.random.default_rng(0)
    changes = {"a": mean_difference(np.array([-0.3, -0.2, -0.25, -0.35]), np.zeros(4), rng),
               "b": mean_difference(np.array([0.3, 0.2, 0.25, 0.35]), np.zeros(4), rng)}
    line = answer_lines(o, changes)[-1]
    assert "a falling" in line and "b still rising" in line
