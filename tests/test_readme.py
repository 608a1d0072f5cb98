"""The README's usage example runs as written (it is the first thing a user copies)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README.md has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    lower, upper = namespace["b"].lower, namespace["b"].upper
    assert lower.shape == upper.shape == (1, 11) and bool((lower <= upper).all())
    assert 0 <= int(namespace["action"]) < 11
    assert "tensor" in capsys.readouterr().out
