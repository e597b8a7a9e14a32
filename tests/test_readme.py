"""The README's quick example runs as written and its command lines parse."""

import pathlib
import re
import shlex

import hapjax.cli

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_quick_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    ns = {}
    exec(compile(blocks[0], "README.md", "exec"), ns)
    out = capsys.readouterr().out
    assert "'OK'" in out and "0.634" in out
    for code in blocks[1:]:  # the later blocks continue the first one's session
        exec(compile(code, "README.md", "exec"), ns)
    assert ns["s"].x.shape == (1000, 6) and ns["exact"].x.shape == (1000, 3)
    assert int((ns["exact"].status == 0).sum()) == 1000  # the closed form is exact everywhere
    assert int((ns["s"].status == 0).sum()) >= 990  # 8 fixed-Jacobian steps from 0.87 mm off


def test_readme_command_lines_parse():
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), re.S)
    lines = [ln.split("#")[0].strip() for block in blocks for ln in block.splitlines()]
    lines = [ln.replace("[", "").replace("]", "") for ln in lines if ln.startswith("hapjax ")]
    assert any(ln.startswith("hapjax map") for ln in lines)  # the main job
    parser = hapjax.cli.build_parser()
    for ln in lines:
        args = parser.parse_args(shlex.split(ln)[1:])
        assert args.command in hapjax.cli.SUBCOMMANDS, ln
