"""The README stays true: the two commands first, and the key table from shared/keys.py."""

import re

from shared.keys import markdown_table
from tests.conftest import ROOT

README = (ROOT / "README.md").read_text()


def test_the_two_commands_come_first():
    first_block = re.search(r"```bash\n(.*?)```", README, re.S).group(1)
    assert first_block.splitlines()[0].startswith("make demo") and "make test" in first_block


def test_key_table_is_the_generated_one():
    table = README.split("<!-- keys:begin -->")[1].split("<!-- keys:end -->")[0].strip()
    assert table == markdown_table(), "paste `ofa keys` between the README markers"


def test_ci_runs_make_test():
    assert "make test" in (ROOT / ".ci" / "run").read_text()
