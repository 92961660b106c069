"""The README's example runs as written: a user's own TorchRL loop over `NavigationEnv`, the ReF-ER memory and
`VRACERLoss` (the block after the ``<!-- example: ... -->`` marker)."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    text = README.read_text()
    found = re.search(r"<!-- example: tests/test_readme.py runs this block -->\n```python\n(.*?)```", text, re.S)
    assert found, "README.md lost its tested example (the marker, then a ```python block)"
    return found.group(1)


@pytest.mark.usefixtures("one_thread")
def test_the_readme_example_trains(capsys):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 30  # an example a reader takes in at a glance
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    memory = namespace["memory"]
    assert memory.gradient_steps > 0 and memory.training_started
    assert "gradient steps" in capsys.readouterr().out
