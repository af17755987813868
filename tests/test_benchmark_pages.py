"""The benchmark results pages: every page says when and on what it was recorded, and a page
written by ``benchmarks/_common.write_result`` gets that line by itself."""

from __future__ import annotations

import datetime as dt
import importlib.util
import re
from pathlib import Path

import pytest

from tests._benchmarks import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def test_every_results_page_says_when_and_where():
    pages = sorted(RESULTS.glob("*.md"))
    assert pages
    recorded = load_benchmark("_common").RECORDED
    lacking = [p.name for p in pages if not recorded.search(p.read_text())]
    assert not lacking, f"results pages without a 'Recorded: DATE on MACHINE' line: {lacking}"


def test_write_result_adds_the_recorded_line_once(tmp_path):
    common = load_benchmark("_common")
    page = tmp_path / "x.md"
    common.write_result(page, "# Title\n\n| a |\n|---|\n| 1 |\n")
    text = page.read_text()
    lines = text.splitlines()
    assert lines[0] == "# Title"
    m = re.fullmatch(r"Recorded: (\d{4}-\d{2}-\d{2}) on (.+)", lines[2])
    assert m, text
    assert dt.date.fromisoformat(m[1]) <= dt.datetime.now(dt.UTC).date()
    assert "CPUs" in m[2] and "load average" in m[2]
    # a page that has its line keeps it, and gets no second one
    common.write_result(page, text)
    assert page.read_text().count("Recorded:") == 1
    # other files (CSV) are written as given
    common.write_result(tmp_path / "x.csv", "a,b\n1,2\n")
    assert (tmp_path / "x.csv").read_text() == "a,b\n1,2\n"


def test_with_recorded_uses_the_given_day():
    text = load_benchmark("_common").with_recorded("# T\nbody\n", today=dt.date(2026, 1, 2))
    assert text.startswith("# T\n\nRecorded: 2026-01-02 on ")
    assert text.endswith("\nbody\n")


def _figures():
    spec = importlib.util.spec_from_file_location("readme_figures",
                                                  ROOT / "scripts" / "readme_figures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_page_table_region_copies_the_recorded_table():
    figures = _figures()
    page = (RESULTS / "load.md").read_text()
    region = "<!-- figures:table:load:1 -->\nstale\n<!-- /figures:table:load:1 -->"
    out = figures.fill(figures.README.read_text() + "\n" + region + "\n")
    body = out.rsplit("<!-- figures:table:load:1 -->\n", 1)[1].split("<!-- /figures")[0]
    assert "stale" not in body
    recorded = re.search(r"^Recorded: (\S+) on ", page, re.M)[1]
    assert body.startswith(f"Recorded {recorded} on "), body
    rows = [line for line in body.splitlines() if line.startswith("| ")]
    page_rows = [line for line in page.splitlines()
                 if line.startswith("| ") and not line.startswith("|---")]
    assert rows == page_rows  # the page's first (and only) table, row for row
    with pytest.raises(ValueError, match="has 1 tables, not 9"):
        figures.page_table("load", 9)
    with pytest.raises(FileNotFoundError):
        figures.page_table("nosuchpage", 1)
