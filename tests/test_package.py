"""Packaging: imports need no optional dependency or GPU; the CLI is wired."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from stdloc.cli import main


def test_import_without_gsplat_kornia_or_cuda():
    code = textwrap.dedent("""
        import importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {"gsplat", "kornia"}:
                    raise ImportError(f"blocked {name}")
        sys.meta_path.insert(0, Block())
        import stdloc, stdloc.render, stdloc.features, stdloc.data.synthetic, stdloc.cli
        import torch
        assert not torch.cuda.is_available()
        assert "gsplat" not in sys.modules and "kornia" not in sys.modules
        print(stdloc.__version__)
    """)
    env = {"CUDA_VISIBLE_DEVICES": "", "PATH": "/usr/bin:/bin"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == __import__("stdloc").__version__


def test_gsplat_backend_without_gsplat_says_how_to_install(monkeypatch):
    from stdloc.render import gsplat_backend

    monkeypatch.setitem(sys.modules, "gsplat", None)  # makes `import gsplat` fail
    try:
        gsplat_backend._import_gsplat()
    except ImportError as exc:
        assert "pip install 'stdloc[cuda]'" in str(exc)
    else:
        raise AssertionError("expected ImportError")


def test_cli_synth_writes_a_readable_dataset(tmp_path, capsys):
    rc = main(["synth", str(tmp_path / "room"), "--width", "64", "--height", "48",
               "--num-train", "6", "--num-test", "2", "--num-points", "500"])
    assert rc == 0
    assert "6 mapping views, 2 queries at 64x48, 500 points" in capsys.readouterr().out
    info = json.loads((tmp_path / "room" / "synthetic.json").read_text())
    assert info["config"]["num_train"] == 6


def test_cli_reports_bad_input_without_traceback(tmp_path, caplog):
    (tmp_path / "x").write_text("not a dataset")
    rc = main(["synth", str(tmp_path)])  # a non-empty folder that is not a synthetic room
    assert rc == 2
    assert f"{tmp_path} exists and is not a stdloc synthetic dataset" in caplog.text


def test_python_m_stdloc_is_the_stdloc_command():
    res = subprocess.run([sys.executable, "-m", "stdloc", "--version"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"stdloc {__import__('stdloc').__version__}"


def test_every_command_help_opens_with_a_description():
    from stdloc.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    for name, command in sub.choices.items():
        assert command.description, name
        assert command.description.split()[0] in command.format_help(), name
    assert "synthetic room" in sub.choices["demo"].description
    assert "--force rebuilds" in sub.choices["demo"].format_help().replace("\n", " ")


def test_progress_off_a_terminal_is_logged_lines_not_redraws(tmp_path):
    """A progress bar whose stream is not a terminal writes no carriage-return redraws; it
    logs a line at most every few seconds and one at the end (``stdloc synth > log``)."""
    code = textwrap.dedent("""
        import logging, time
        logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
        from stdloc.progress import progress_bar
        for _ in progress_bar(range(40), desc="steps", mininterval=0.25):
            time.sleep(0.025)
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert "\r" not in res.stderr
    lines = res.stderr.splitlines()
    # 1 s of work: a line about every 0.25 s, then the final one
    assert 2 <= len(lines) <= 6 and all(ln.startswith("stdloc.progress: steps:")
                                        for ln in lines), lines
    assert lines[-1].startswith("stdloc.progress: steps: 100% 40/40"), lines
    rc = subprocess.run([sys.executable, "-m", "stdloc", "synth", str(tmp_path / "room"),
                         "--width", "64", "--height", "48", "--num-train", "6", "--num-test",
                         "2", "--num-points", "500"], capture_output=True, text=True,
                        timeout=300)
    assert rc.returncode == 0, rc.stderr
    assert "\r" not in rc.stderr and "synthetic views: 100% 8/8" in rc.stderr, rc.stderr
