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
