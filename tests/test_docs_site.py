"""The documentation site builds in strict mode (``make docs``): every page, its links and
figures (those beside the runs included) and the API reference from the docstrings."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_site_builds_strict_with_the_api_reference(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    res = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    api = (site / "api" / "modules" / "index.html").read_text()
    assert "TemperatureScaler" in api and "UncertaintyAwareSelector" in api
    # the docstrings' Sphinx roles (":meth:`save`") show as the names alone
    assert ":meth:" not in api and ":class:" not in api and "<code>save</code>" in api
    # a figure that lives beside its run is on the site too
    assert (site / "_repo" / "outputs" / "ten_task" / "study" / "figure2.png").is_file()
    assert (site / "results" / "index.html").is_file()
    # one page per study; a study page (one folder down) shows its run's figure
    page = (site / "studies" / "ten-task" / "index.html").read_text()
    assert "_repo/outputs/ten_task/study/figure2.png" in page
