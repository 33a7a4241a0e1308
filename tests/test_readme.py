"""The README's Python quickstart runs as written and its numbers make sense."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parent.parent / "README.md"


def test_quickstart_runs(capsys):
    text = README.read_text()
    block = re.search(r"## Quickstart \(Python\)\s+```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README quickstart", "exec"), namespace)
    truth, result, trial = namespace["truth"], namespace["result"], namespace["trial"]
    # the fit of a noisy experiment lands near the truth, with an error bar
    assert abs(float(result.params.a) - float(truth.a)) < 5 * result.standard_errors["a"]
    assert result.converged
    # the combined controller tracks the paper's reference to about a degree
    assert 0.0 < float(trial.rms_deg) < 3.0
    assert np.ptp(np.asarray(namespace["out"].angle_deg)) > 5.0
