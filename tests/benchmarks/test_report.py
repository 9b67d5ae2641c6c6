"""docs/results.md and README's demo table are what ``benchmarks/report.py``
generates from the committed results: a rerun changes the JSON, and the page
must be regenerated with it."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def report(load_benchmark):
    return load_benchmark("report")


def test_results_page_is_current(report):
    page = (ROOT / "docs" / "results.md").read_text()
    assert page == report.render_page(), "run: python benchmarks/report.py"


def test_readme_demo_table_is_current(report):
    readme = (ROOT / "README.md").read_text()
    assert readme == report.render_readme(readme), "run: python benchmarks/report.py"
    assert "| saporm | PCBF | 3 |" in readme


def test_every_template_section_is_rendered_once(report, tmp_path, monkeypatch):
    template = tmp_path / "template.md"
    template.write_text("# T\n<!-- models -->\n")
    monkeypatch.setattr(report, "TEMPLATE", template)
    with pytest.raises(KeyError, match="never placed"):
        report.render_page()
    template.write_text("<!-- no_such_section -->\n")
    with pytest.raises(KeyError, match="no_such_section"):
        report.render_page()


def test_ingest_keeps_the_rows_and_the_command(report, tmp_path, monkeypatch):
    import json

    csv = tmp_path / "results.csv"
    csv.write_text("algo,filter,seed,mean_return\nppo,False,0,-1.5\nppo,True,0,-1.0\n")
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    path = report.ingest(csv, "run", "pcbf compare --x")
    data = json.loads(path.read_text())
    assert data["meta"]["command"] == "pcbf compare --x"
    assert [r["mean_return"] for r in data["rows"]] == [-1.5, -1.0]
