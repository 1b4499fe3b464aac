"""The closed loop's results in the paper's Table 1 layout, and why picks fail: sections,
failure causes summed from hand-built episode metrics, strict JSON, the failures chart."""

import csv
import io
import json
import math
import warnings

import pytest

from labelkit.closed_loop.failure_chart import write_failure_chart
from labelkit.closed_loop.metrics import EpisodeMetrics
from labelkit.closed_loop.report import (
    aggregate,
    cause_group,
    cause_order,
    csv_text,
    display_name,
    markdown,
    policy_group,
    results_json,
)
from labelkit.studies.report import PAPER_RESULTS, Table, paper_key, paper_sr

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _episode(failures: dict[str, int], pose: float = math.nan, stale: float = math.nan):
    fail = sum(failures.values())
    return EpisodeMetrics(n0=6, succ=4, fail=fail, rc=0, spill=0, left=2, od=0.5, ld=1.0,
                          fps=20.0, attempts=4 + fail, end_reason="cleared", failures=failures,
                          pose_error_cm=pose, stale_cm=stale)  # fmt: skip


def _rows(difficulties=("easy",)):
    specs = [("model:runs/a.pt", False), ("sph", True), ("fit:sph", False),
             ("fit:vlm:gemini", False), ("random", True)]  # fmt: skip
    episodes = [
        _episode({"no_seal:off_face": 2, "missed": 1}, pose=1.0, stale=0.5),
        _episode({"contact_other": 1, "seal_lost:pull": 1, "mystery": 1}, pose=3.0),
    ]
    return [aggregate(p, d, priv, episodes, [1.0, 2.0]) for p, priv in specs for d in difficulties]


@pytest.mark.parametrize(
    ("spec", "privileged", "group"),
    [
        ("fit:sph", False, "heuristic"),
        ("fit:distance", False, "heuristic"),
        ("fit:random", False, "heuristic"),
        ("fit:vlm", False, "two-stage"),
        ("fit:vlm:gemini", False, "two-stage"),
        ("sph", True, "privileged"),
        ("height", True, "privileged"),
        ("vlm:claude", True, "privileged"),
        ("model:x.pt", True, "privileged"),
        ("model:x.pt", False, "unified"),
        ("mystery", True, "privileged"),
        ("mystery", False, "heuristic"),
    ],
)
def test_specs_fall_into_the_papers_sections(spec, privileged, group):
    assert policy_group(spec, privileged) == group


@pytest.mark.parametrize(
    ("spec", "privileged", "name"),
    [
        ("sph", True, "GT+SPH"),
        ("random", True, "GT+random"),
        ("fit:sph", False, "Fit+SPH"),
        ("fit:vlm:gemini", False, "Fit+VLM (gemini)"),
        ("vlm", True, "GT+VLM"),
        ("model:x.pt", False, "OrderMind"),
        ("model:x.pt", True, "OrderMind (GT boxes)"),
        ("mystery", False, "mystery"),
    ],
)
def test_display_names_follow_the_paper(spec, privileged, name):
    assert display_name(spec, privileged) == name


def test_causes_group_and_sort_known_codes_first():
    assert [cause_group(c) for c in ("no_seal:curved", "dropped", "missed", "contact_other",
                                     "not_exposed", "mystery")] == [
        "seal", "grip", "aim", "ordering", "refusal", "other",
    ]  # fmt: skip
    assert cause_order(["zz", "missed", "no_seal:tilted", "aa"]) == [
        "no_seal:tilted", "missed", "aa", "zz",
    ]  # fmt: skip


def test_failures_and_errors_are_aggregated_over_episodes():
    row = _rows()[0]
    assert row.failures == {"no_seal:off_face": 2, "seal_lost:pull": 1, "missed": 1,
                            "contact_other": 1, "mystery": 1}  # fmt: skip
    assert list(row.failures)[:3] == ["no_seal:off_face", "seal_lost:pull", "missed"]
    assert row.failures_per_episode["no_seal:off_face"] == 1.0
    assert row.pose_error_cm.mean == pytest.approx(2.0)
    assert row.pose_error_cm.std == pytest.approx(math.sqrt(2.0))
    assert row.stale_cm.mean == 0.5 and row.stale_cm.std == 0.0  # NaN episode skipped
    assert math.isnan(row.angle_error_deg.mean)
    assert row.group == "unified"


def test_markdown_has_sections_privilege_and_why_picks_fail():
    text = markdown(_rows(("easy", "hard")))
    for title in ("Heuristic pipeline", "Two-stage framework", "Privileged two-stage framework",
                  "Unified framework"):  # fmt: skip
        assert text.count(f"| **{title}** |") == 4  # two tables per difficulty
    assert "| Framework | Privilege |" in text
    assert "| GT+SPH (`sph`) | ✓ |" in text and "| Fit+SPH (`fit:sph`) | ✗ |" in text
    assert text.count("Why picks fail") == 2
    easy = text.split("### hard")[0]
    assert easy.index("Fit+SPH (`fit:sph`)") < easy.index("Fit+VLM") < easy.index("GT+SPH")
    assert easy.index("GT+random") < easy.index("OrderMind (`model:runs/a.pt`)")
    # per episode: seal 1.0, grip 0.5, aim 0.5, ordering 0.5, refusal 0, other 0.5
    assert "| 3.00 | 1.00 | 0.50 | 0.50 | 0.50 | 0.00 | 0.50 | no_seal:off_face 1.00" in easy


def test_markdown_omits_empty_sections():
    text = markdown([r for r in _rows() if r.policy in ("sph", "random")])
    assert "Privileged two-stage framework" in text
    assert "Heuristic pipeline" not in text and "Unified framework" not in text


def test_results_json_is_strict_with_nulls_and_the_paper_layout():
    text = results_json(_rows(("easy", "hard")))
    rows = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    assert [r["group"] for r in rows[:5]] == [
        "heuristic", "two-stage", "privileged", "privileged", "unified",
    ]  # fmt: skip
    assert [r["layout_index"] for r in rows] == [0, 1, 2, 3, 4] * 2
    first = rows[0]
    assert first["angle_error_deg"] is None and first["angle_error_deg_std"] is None
    assert first["pose_error_cm"] == pytest.approx(2.0)
    assert first["failures"]["no_seal:off_face"] == 2
    assert first["failure_groups_per_episode"]["seal"] == 1.0
    assert first["framework"] == "Fit+SPH"


def test_csv_keeps_one_row_per_policy_and_difficulty():
    rows = list(csv.DictReader(io.StringIO(csv_text(_rows(("easy", "hard"))))))
    assert len(rows) == 10
    sph = next(r for r in rows if r["policy"] == "sph" and r["difficulty"] == "hard")
    assert sph["group"] == "privileged" and sph["framework"] == "GT+SPH"
    assert float(sph["failures_seal_per_episode"]) == 1.0
    assert sph["failures"].split(";")[0] == "no_seal:off_face=2"
    assert sph["angle_error_deg"] == "nan" and float(sph["pose_error_cm"]) == 2.0


def test_failure_chart_is_a_png(tmp_path):
    rows = _rows(("easy", "hard"))
    long_spec = "model:/" + "/".join(["some-long-study-folder"] * 6) + "/last.pt"
    rows.append(aggregate(long_spec, "easy", False, [_episode({"missed": 1})], [1.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a label too long for the layout warns
        path = write_failure_chart(tmp_path / "failures.png", rows)
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 1000
    assert not list(tmp_path.glob("*.tmp"))


def test_paper_figures_match_the_tex():
    assert paper_sr("sph", 1, "moderate") == 96.3 and paper_sr("sph", 1, "easy") is None
    assert paper_sr(paper_key("fit:sph", False), 1, "hard") == 76.4
    assert paper_sr(paper_key("model:x.pt", False, "mini"), 1, "moderate") == 89.6
    assert paper_sr(paper_key("model:x.pt", False, "full"), 1, "easy") == 96.5
    assert paper_key("model:x.pt", True, "mini") == "model:x.pt"  # no privileged figure
    assert PAPER_RESULTS["ordermind", 10].ld == 4.7
    assert paper_sr("random", 1, "hard") == 68.88


def test_table_sections_print_in_markdown_and_lead_csv_and_json():
    table = Table("T", ["A", "B"], [["x", 1.0], ["y", 2.0], ["z", 3.0]],
                  sections=["One", "One", "Two"])  # fmt: skip
    md = table.markdown()
    assert md.count("| **One** |") == 1 and md.count("| **Two** |") == 1
    assert table.csv().splitlines()[0] == "Section,A,B"
    assert table.records()[2] == {"Section": "Two", "A": "z", "B": 3.0}
    with pytest.raises(ValueError, match="2 section titles for 3 rows"):
        Table("T", ["A"], [["x"], ["y"], ["z"]], sections=["One", "Two"])


def test_a_chart_without_failures_has_no_negative_axis():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from labelkit.closed_loop.failure_chart import failure_figure

    rows = [aggregate("sph", "easy", True, [_episode({})], [1.0])]
    fig = failure_figure(rows)
    (ax,) = fig.axes
    assert ax.get_xlim() == (0.0, 1.0)
    assert "no failed attempts" in [t.get_text() for t in ax.texts]
    fig = failure_figure(_rows())
    assert all(ax.get_xlim()[0] == 0.0 and ax.get_xlim()[1] > 0 for ax in fig.axes)
    plt.close("all")


def test_one_episode_and_nothing_measured_say_n_a_with_the_reason():
    from labelkit.closed_loop.metrics import format_mean_std, summarize

    assert summarize([72.0]).format() == "72.0 ± n/a (1 episode)"
    assert summarize([50.0, 100.0]).format() == "75.0 ± 35.4"
    assert summarize([math.nan]).format() == "n/a (not measured)"
    assert format_mean_std(None, None, 3) == "n/a (not measured)"
    table = markdown([aggregate("sph", "easy", True, [_episode({"missed": 1})], [1.0])])
    assert "± 0.0" not in table and "± n/a (1 episode)" in table and "nan" not in table
