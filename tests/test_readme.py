"""The README's Python example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    out = capsys.readouterr().out
    m = re.search(r"joint error ([0-9.]+) mm", out)
    assert m, out
    # the tracker on its own fitted body: a plausible error, far below a standing-pose ceiling
    assert 0 < float(m.group(1)) < 150
