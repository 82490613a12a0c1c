"""The README's "Use it from Python" block runs as written and prints what the README says."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _section_code() -> tuple[str, str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Use it from Python", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, flags=re.S).group(1)
    return code, section


@pytest.mark.timeout(240)
def test_use_it_from_python_runs() -> None:
    code, section = _section_code()
    out = io.StringIO()
    scope: dict = {"__name__": "__readme__"}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), scope)
    assert scope["trajectory"].success
    assert len(scope["found"]) > 0 and len(scope["found"]) < len(scope["features"])
    printed = out.getvalue().splitlines()
    quoted = re.findall(r"`([^`]*(?:features|clearance)[^`]*)`", section.replace("\n", " "))
    # the README quotes what the block prints; the numbers may drift with the pipeline
    shape = [re.sub(r"\d+(\.\d+)?", "#", line) for line in printed]
    assert shape == [re.sub(r"\d+(\.\d+)?", "#", q) for q in quoted[-len(printed) :]]
    assert printed[0].startswith(f"{len(scope['features'])} features, {len(scope['found'])} in")
