"""The README's Python quickstart runs as written, prints what the README
shows, and its numbers make sense: every fitted value within three standard
errors of the truth, and the combined controller tracking to under a degree."""

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
# "name   value ± se   (truth x)"
ROW = re.compile(r"^(\w+)\s+(\S+) ± (\S+)\s+\(truth (\S+)\)$")
RMS = re.compile(r"^controller D on the truth: rms (\S+) deg$")


def _parse(text: str) -> tuple[dict[str, tuple[float, float, float]], float]:
    rows, rms = {}, None
    for line in text.strip().splitlines():
        if m := ROW.match(line.strip()):
            rows[m.group(1)] = tuple(float(g) for g in m.group(2, 3, 4))
        elif m := RMS.match(line.strip()):
            rms = float(m.group(1))
        else:
            raise AssertionError(f"unexpected quickstart line {line!r}")
    return rows, rms


def test_quickstart_runs(capsys):
    text = README.read_text()
    block = re.search(r"## Quickstart \(Python\)\n.*?```python\n(.*?)```", text, re.S).group(1)
    shown = re.search(r"## Quickstart \(Python\)\n.*?```python\n.*?```.*?```text\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README quickstart", "exec"), namespace)
    printed = capsys.readouterr()
    rows, rms = _parse(printed.out)
    assert printed.err == ""  # quiet: no progress lines
    truth, result = namespace["truth"], namespace["result"]
    assert result.converged
    assert list(rows) == ["a", "tau_s", "h1", "h2_s_per_deg", "thr_deg_per_s", "M_p0_Nm", "C_p_deg_per_Nm"]
    for name, (value, se, true) in rows.items():
        assert se > 0 and abs(value - true) < 3 * se, (name, value, se, true)
    assert rows["a"][2] == pytest.approx(float(truth.a), rel=1e-3)
    assert rms == pytest.approx(float(namespace["trial"].rms_deg), abs=1e-3)
    assert 0.0 < rms < 1.0
    assert np.ptp(np.asarray(namespace["out"].angle_deg)) > 5.0
    # what the README shows is what it prints (to the printed digits)
    shown_rows, shown_rms = _parse(shown)
    assert list(shown_rows) == list(rows)
    for name in rows:
        np.testing.assert_allclose(shown_rows[name], rows[name], rtol=2e-3, err_msg=name)
    assert shown_rms == pytest.approx(rms, abs=2e-3)
