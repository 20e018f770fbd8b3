"""``stdloc bench``: recipe validation, the serial table, resuming, and Ray reproducing it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from stdloc.bench import RecipeError, load_recipe, parse_recipe
from stdloc.bench.table import CURVE_PERCENT, recall_curves
from stdloc.cli import main

REPO = Path(__file__).resolve().parents[1]

#: What varies between two runs of the same recipe: wall-clock times.
TIMES = ("ms_per_query", "mapping_s")


def _bench(name: str, threads: int, localizer: str) -> tuple[str, str]:
    """A recipe's ``[bench]`` table (sift-pnp the baseline) and its two methods: stdloc with
    the ``localizer`` options and sift-pnp."""
    return (f'[bench]\nname = "{name}"\nbaseline = "sift-pnp"\nthreads = {threads}\n',
            f'[[methods]]\nname = "stdloc"\nlocalizer = {{{localizer}}}\n\n'
            '[[methods]]\nname = "sift-pnp"\n')


def _recipe(small_room: Path, small_map: Path, tiny: Path) -> str:
    """Two scenes (the session's room map, used as it is, and the tiny room mapped here in a
    few steps) and both methods."""
    bench, methods = _bench("test", 1, "iterations = 1, fine_longest_edge = 320")
    return f"""{bench}
[[scenes]]
name = "room"
path = "{small_room}"
map_dir = "{small_map}"
max_queries = 6

[[scenes]]
name = "tiny"
path = "{tiny}"
[scenes.map]
gaussians = {{steps = 30, checkpoint_every = 0}}
detector = {{steps = 20}}

{methods}"""


@pytest.fixture(scope="module")
def recipe_file(small_room: Path, small_map: Path, tiny_synthetic_dataset: Path,
                tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("recipe") / "test.toml"
    path.write_text(_recipe(small_room, small_map, tiny_synthetic_dataset))
    return path


@pytest.fixture(scope="module")
def serial(recipe_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench_serial")
    assert main(["bench", str(recipe_file), "--output", str(out), "--no-progress"]) == 0
    return out


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _without_times(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMES} for r in rows]


def test_table_has_every_scene_and_method(serial: Path) -> None:
    summary = _summary(serial)
    rows = {(r["scene"], r["method"]): r for r in summary["rows"]}
    assert set(rows) == {(s, m) for s in ("room", "tiny") for m in ("stdloc", "sift-pnp")}
    room_stdloc, room_sift = rows["room", "stdloc"], rows["room", "sift-pnp"]
    # same queries, one scene radius for both methods
    assert room_stdloc["num_queries"] == room_sift["num_queries"] == 6
    assert room_stdloc["scene_radius"] == room_sift["scene_radius"] > 1.0
    assert room_stdloc["stage"] == "photo" and room_sift["stage"] == "sparse"
    # the room map localizes: the demo room's accuracy, not just "ran"
    assert room_stdloc["success_rate"] == 1.0 and room_stdloc["median_translation_error"] < 0.03
    # SIFT + PnP localizes all 6 room queries (measured median 3.2 mm, 124 inliers)
    assert room_sift["success_rate"] == 1.0 and room_sift["median_translation_error"] < 0.01
    assert room_sift["median_inliers"] >= 40
    for r in summary["rows"]:
        assert r["map_mb"] > 0 and r["mapping_s"] > 0 and r["ms_per_query"] > 0
    ratio = summary["ratios"][0]
    assert ratio["baseline"] == "sift-pnp" and ratio["scene"] == "room"
    # stdloc's error over SIFT's on this room at 160x120 (measured 2.9x / 2.8x, one dense
    # iteration at 320 px): a regression of either method moves it out of this range
    assert 0.2 < ratio["median_translation_error"] < 6.0, ratio
    assert 0.2 < ratio["median_rotation_error_deg"] < 6.0, ratio
    assert f"{ratio['median_translation_error']:.2f}" in (serial / "summary.md").read_text()
    # paired statistics on the same six queries, from the per-query errors
    paired = ratio["paired"]
    assert paired["num_queries"] == 6
    mine = np.asarray(summary["errors"]["room/stdloc"]["translation"])
    base = np.asarray(summary["errors"]["room/sift-pnp"]["translation"])
    assert summary["errors"]["room/stdloc"]["names"] == summary["errors"]["room/sift-pnp"]["names"]
    t = paired["translation"]
    assert (t["wins"], t["losses"]) == (int(np.sum(mine < base)), int(np.sum(mine > base)))
    lo, hi = t["ratio_ci95"]
    assert lo <= ratio["median_translation_error"] <= hi, (lo, hi)
    assert f"{t['wins']} / {t['losses']}" in (serial / "summary.md").read_text()
    # the cells' own evaluation files are those of `stdloc evaluate`
    cell = json.loads((serial / "cells/room/stdloc/summary.json").read_text())
    assert cell["dense"]["median_translation_error"] == room_stdloc["median_translation_error"]
    assert len((serial / "cells/room/stdloc/poses.txt").read_text().splitlines()) == 6
    assert not (serial / "maps" / "room").exists()  # map_dir is used as it is
    assert (serial / "maps/tiny/gaussians.ply").is_file()


def test_markdown_and_recall_curves_hold_the_rows(serial: Path) -> None:
    summary = _summary(serial)
    text = (serial / "summary.md").read_text()
    assert "## room" in text and "## tiny" in text and "## averaged over the scenes" in text
    assert "ratios against sift-pnp" in text
    stdloc = next(r for r in summary["rows"] if (r["scene"], r["method"]) == ("room", "stdloc"))
    cm = 100 * stdloc["median_translation_error"]
    assert f"{cm:.3g} / {stdloc['median_rotation_error_deg']:.3g}" in text
    curves = recall_curves(summary)
    i2 = int(np.flatnonzero(CURVE_PERCENT == 2.0)[0])
    for r in summary["rows"]:
        curve = curves[r["scene"]][r["method"]]
        assert np.all(np.diff(curve) >= 0)  # a recall curve never falls
        assert curve[i2] == pytest.approx(r["recall_relative"]["2pct_2deg"])
    png = (serial / "recall.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_rerun_reuses_every_cell(serial: Path, recipe_file: Path) -> None:
    stamps = {p: p.stat().st_mtime_ns for p in serial.glob("cells/*/*/cell.json")}
    before = _summary(serial)
    assert main(["bench", str(recipe_file), "--output", str(serial), "--no-progress"]) == 0
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert _summary(serial)["rows"] == before["rows"]  # times included: nothing was redone


def test_ray_reproduces_the_serial_table(serial: Path, recipe_file: Path,
                                         tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    assert main(["bench", str(recipe_file), "--output", str(out), "--no-progress", "--ray",
                 "--ray-cpus", "2", "--ray-batch", "2"]) == 0
    a, b = _summary(serial), _summary(out)
    assert b["engine"] == "ray" and a["engine"] == "serial"
    assert _without_times(b["rows"]) == _without_times(a["rows"])
    assert b["errors"] == a["errors"]
    for cell in ("room/stdloc", "room/sift-pnp", "tiny/stdloc", "tiny/sift-pnp"):
        qa = json.loads((serial / "cells" / cell / "queries.json").read_text())
        qb = json.loads((out / "cells" / cell / "queries.json").read_text())
        assert [q["pose"] for q in qb] == [q["pose"] for q in qa]
        assert [q["reason"] for q in qb] == [q["reason"] for q in qa]
    # the tiny room was mapped in a Ray task: the same map files
    ma = json.loads((serial / "maps/tiny/map.json").read_text())["stages"]
    mb = json.loads((out / "maps/tiny/map.json").read_text())["stages"]
    assert {s: ma[s]["sha256"] for s in ma} == {s: mb[s]["sha256"] for s in mb}


def test_evaluate_on_ray_equals_serial(small_map: Path, small_room: Path,
                                       tmp_path: Path) -> None:
    pytest.importorskip("ray")
    common = [str(small_map), str(small_room), "--iterations", "1", "--fine-longest-edge",
              "320", "--no-progress"]
    import torch

    threads = torch.get_num_threads()
    assert main(["evaluate", *common, "--output", str(tmp_path / "serial")]) == 0
    assert main(["evaluate", *common, "--output", str(tmp_path / "ray"), "--ray",
                 "--ray-cpus", str(threads), "--ray-batch", "7"]) == 0
    qa = json.loads((tmp_path / "serial/queries.json").read_text())
    qb = json.loads((tmp_path / "ray/queries.json").read_text())
    assert len(qa) == 20 and [q["name"] for q in qb] == [q["name"] for q in qa]
    assert [q["pose"] for q in qb] == [q["pose"] for q in qa]
    sa = json.loads((tmp_path / "serial/summary.json").read_text())
    sb = json.loads((tmp_path / "ray/summary.json").read_text())
    assert sb["dense"] == sa["dense"] and sb["sparse"] == sa["sparse"]


# -- recipe validation ---------------------------------------------------------------------------

_SCENE = '[[scenes]]\nname = "a"\npath = "data"\n'
_METHOD = '[[methods]]\nname = "stdloc"\n'


@pytest.mark.parametrize(("text", "message"), [
    ("scenes = [", "not valid TOML"),
    (_METHOD, "missing field 'scenes'"),
    (_SCENE, "missing field 'methods'"),
    (_SCENE + _METHOD + "[extra]\n", "unknown fields ['extra']"),
    ('[[scenes]]\npath = "x"\n' + _METHOD, "scenes[0]: missing field 'name'"),
    ('[[scenes]]\nname = "a/b"\npath = "x"\n' + _METHOD, "scenes[0].name: expected letters"),
    (_SCENE + _SCENE + _METHOD, "scenes[1].name: expected a name not used before"),
    ('[[scenes]]\nname = "a"\n' + _METHOD, "give exactly one of 'path' and 'synthetic'"),
    ('[[scenes]]\nname = "a"\nsynthetic = {kind = "cube"}\n' + _METHOD,
     "scenes[0].synthetic.kind: expected room or object, got 'cube'"),
    (_SCENE + 'format = "nerf"\n' + _METHOD, "scenes[0].format: expected auto | colmap"),
    (_SCENE + "max_queries = 0\n" + _METHOD, "scenes[0].max_queries: expected a positive"),
    (_SCENE + "clahe = 1\n" + _METHOD, "scenes[0].clahe: expected true or false, got 1"),
    (_SCENE + 'map_dir = "m"\n[scenes.map]\npreset = "paper"\n' + _METHOD,
     "give 'map_dir' (a map built before) or [scenes.map]"),
    (_SCENE + "[scenes.map]\nsteps = 5\n" + _METHOD, "scenes[0].map: unknown fields ['steps']"),
    (_SCENE + "[scenes.map]\nphotos = 5\n" + _METHOD,
     "scenes[0].map.photos: expected a table of photos config fields"),
    (_SCENE + '[[methods]]\nname = "x"\nkind = "orb"\n',
     "methods[0].kind: expected stdloc | sift-pnp, got 'orb'"),
    (_SCENE + _METHOD + "localizer = {iteration = 2}\n",
     "methods[0]: unknown localizer options ['iteration']"),
    (_SCENE + '[[methods]]\nname = "sift-pnp"\nbaseline = {top_k = 3}\n',
     "methods[0]: unknown SiftPnPConfig keys ['top_k']"),
    (_SCENE + '[[methods]]\nname = "sift-pnp"\nlocalizer = {iterations = 1}\n',
     "'localizer' and 'map' apply to kind 'stdloc' only"),
    ('[bench]\nbaseline = "orb"\n' + _SCENE + _METHOD,
     "bench.baseline: expected one of the methods ['stdloc'], got 'orb'"),
    ("[bench]\nthreads = -1\n" + _SCENE + _METHOD, "bench.threads: expected an integer >= 0"),
])
def test_bad_recipes_name_the_entry_and_field(text: str, message: str) -> None:
    with pytest.raises(RecipeError) as info:
        parse_recipe(text, "my.toml")
    assert str(info.value).startswith("my.toml: ") and message in str(info.value)


def test_recipe_paths_resolve_against_the_recipe_folder(tmp_path: Path) -> None:
    (tmp_path / "r").mkdir()
    path = tmp_path / "r" / "x.toml"
    path.write_text(_SCENE + 'map_dir = "../maps/a"\n' + _METHOD)
    recipe = load_recipe(path)
    assert recipe.name == "x" and recipe.threads == 0 and recipe.baseline is None
    assert recipe.scenes[0].path == (tmp_path / "r" / "data").resolve()
    assert recipe.scenes[0].map_dir == (tmp_path / "maps" / "a").resolve()
    assert recipe.methods[0].kind == "stdloc"  # the kind defaults to the name


def test_bad_mapping_override_fails_before_any_work(tmp_path: Path,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "x.toml"
    path.write_text(_SCENE + "[scenes.map]\ngaussians = {stepz = 3}\n" + _METHOD)
    assert main(["bench", str(path), "--output", str(tmp_path / "out")]) == 2
    # the message names the recipe, the cell, the bad key and what is accepted
    assert f"{path}: scene 'a', method 'stdloc': mapping settings" in caplog.text
    assert "unknown gaussians setting keys ['stepz']; valid keys: [" in caplog.text
    assert "'steps'" in caplog.text
    assert not (tmp_path / "out" / "maps").exists()


def test_a_recipe_map_table_takes_every_stage_of_stdloc_map(tmp_path: Path) -> None:
    """[scenes.map] and a method's map take the keys of ``stdloc map --set/--config``, the
    photos and detector tables included."""
    recipe = parse_recipe(_SCENE + "[scenes.map]\nphotos = {enabled = false}\n"
                          + _METHOD + "map = {detector = {enabled = true}}\n", "my.toml")
    assert recipe.scenes[0].map == {"photos": {"enabled": False}}
    assert recipe.methods[0].map == {"detector": {"enabled": True}}


@pytest.mark.parametrize("name", ["demo", "object", "realdata", "realdata-folds", "7scenes",
                                  "cambridge"])
def test_shipped_recipes_parse(name: str) -> None:
    recipe = load_recipe(REPO / "recipes" / f"{name}.toml")
    kinds = {m.kind for m in recipe.methods}
    assert kinds == {"stdloc", "sift-pnp"} and recipe.baseline == "sift-pnp"
    assert all(math.isfinite(s.gpus) for s in recipe.scenes)
    if name != "realdata-folds":  # every paper-facing recipe has the paper's pipeline too
        paper = [m for m in recipe.methods if m.name == "stdloc-paper"]
        assert len(paper) == 1 and paper[0].localizer.get("photos") is False, name
    else:
        assert all(s.folds == 5 for s in recipe.scenes)


def test_own_errors_split_what_two_methods_share_from_their_own() -> None:
    """A ground-truth error shared by both methods is told apart from each one's own, where
    the ratio of their error sizes cannot show it."""
    from stdloc.bench.stats import own_errors

    rng = np.random.default_rng(0)
    n = 4000
    truth = rng.normal(0.0, 2.0, (n, 3))  # the ground truth's error: larger than either's
    a = rng.normal(0.0, 1.0, (n, 3)) + truth
    b = rng.normal(0.0, 0.5, (n, 3)) + truth
    out = own_errors(a, b, resamples=200)
    assert out["num_queries"] == n
    np.testing.assert_allclose([out["own_a"], out["own_b"], out["shared"]],
                               np.sqrt(3) * np.array([1.0, 0.5, 2.0]), rtol=0.08)
    # the sizes against the truth differ by 1.1x, the methods' own errors by 2x
    assert out["rms_a"] / out["rms_b"] < 1.15
    lo, hi = out["ratio_ci95"]
    assert 1.6 < lo < out["ratio"] < hi < 2.4
    assert own_errors(a, b, resamples=200) == out  # seeded
    with pytest.raises(ValueError, match=r"two \[n, k\] arrays"):
        own_errors(a, b[:10])


def test_paired_comparison_counts_queries_and_bootstraps_the_ratio() -> None:
    """Wins and losses per query, failures as infinitely wrong, and a seeded bootstrap
    interval that holds the ratio of the medians and narrows with more queries."""
    from stdloc.bench.stats import paired_comparison

    rng = np.random.default_rng(0)
    base = rng.uniform(1.0, 2.0, 60)
    method = base * rng.uniform(0.4, 0.8, 60)  # better on every query, about 0.6x
    method[:5] = math.inf  # five failures: five losses
    errors = {"translation": method, "rotation_deg": method}
    out = paired_comparison(errors, {"translation": base, "rotation_deg": base})
    t = out["translation"]
    assert out["num_queries"] == 60 and (t["wins"], t["losses"], t["ties"]) == (55, 5, 0)
    lo, hi = t["ratio_ci95"]
    point = np.median(method) / np.median(base)
    assert lo < point < hi < 1.0 and lo > 0.4, (lo, point, hi)
    again = paired_comparison(errors, {"translation": base, "rotation_deg": base})
    assert again == out  # seeded: the same interval on a rerun
    few = paired_comparison({k: v[5:11] for k, v in errors.items()},
                            {"translation": base[5:11], "rotation_deg": base[5:11]})
    assert few["translation"]["ratio_ci95"][1] - few["translation"]["ratio_ci95"][0] > hi - lo
    both_fail = paired_comparison({"translation": [math.inf] * 3, "rotation_deg": [1.0] * 3},
                                  {"translation": [math.inf] * 3, "rotation_deg": [1.0] * 3})
    assert both_fail["translation"] == {"wins": 0, "losses": 0, "ties": 3,
                                        "ratio_ci95": [None, None]}
    assert both_fail["rotation_deg"]["ratio_ci95"] == [1.0, 1.0]
    with pytest.raises(ValueError, match="same queries: 2 against 3"):
        paired_comparison({"translation": [1, 2], "rotation_deg": [1, 2]},
                          {"translation": [1, 2, 3], "rotation_deg": [1, 2, 3]})


def test_folds_make_every_photo_a_query_of_a_map_built_without_it(
        small_room: Path, tmp_path: Path) -> None:
    """``--folds 2`` on the demo room (60 + 20 photos): two maps of 40 photos each, every one
    of the 80 photos a query exactly once, for both methods, merged into one row each with
    its paired statistics."""
    recipe = tmp_path / "folds.toml"
    bench, methods = _bench("folds", 2, "iterations = 1")
    recipe.write_text(f"""{bench}
[[scenes]]
name = "room"
path = "{small_room}"
[scenes.map]
gaussians = {{steps = 30, checkpoint_every = 0}}

{methods}""")
    out = tmp_path / "out"
    assert main(["bench", str(recipe), "--output", str(out), "--folds", "2",
                 "--no-progress"]) == 0
    summary = _summary(out)
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == {"stdloc", "sift-pnp"}
    assert all(r["scene"] == "room" and r["folds"] == 2 and r["num_queries"] == 80
               for r in rows.values())
    # both localize: measured 0.34 cm at 84 % (a 30-step map: verification rejects the
    # rest) and SIFT 0.34 cm at 99 %
    assert rows["stdloc"]["success_rate"] > 0.7 and rows["sift-pnp"]["success_rate"] > 0.9
    assert all(r["median_translation_error"] < 0.01 for r in rows.values()), rows
    from stdloc.data import load_dataset

    everyone = sorted(f.name for f in load_dataset(small_room).frames)
    for method in rows:
        names = [r["name"] for r in json.loads((out / f"cells/room/{method}/queries.json")
                                              .read_text())]
        assert sorted(names) == everyone, method
    for k in (0, 1):
        meta = json.loads((out / f"maps/room/fold{k}/map.json").read_text())
        assert meta["scene"]["num_mapping_frames"] == 40
        held = {r["name"] for r in json.loads((out / f"cells/room/fold{k}/stdloc/queries.json")
                                              .read_text())}
        assert held == set(everyone[k::2])
    (ratio,) = summary["ratios"]
    assert ratio["scene"] == "room" and ratio["paired"]["num_queries"] == 80
    assert "80 queries (2 folds" in (out / "summary.md").read_text()


def test_a_fold_named_by_data_at_k_of_n_is_that_folds_scene(small_room: Path) -> None:
    """``DATA@K/N`` (the benchmarks' name for a fold map's queries) gives fold K's queries:
    every ``N``-th photo from the ``K``-th; a fold outside ``[0, N)`` or not ``K/N`` is named
    in the error."""
    from stdloc.bench.folds import load_fold
    from stdloc.data import load_dataset

    everyone = sorted(f.name for f in load_dataset(small_room).frames)
    assert [f.name for f in load_fold(f"{small_room}@1/4").split("test")] == everyone[1::4]
    assert len(load_fold(str(small_room)).split("test")) == 20  # the dataset's own split
    for bad, match in (("@4/4", "fold K must be in"), ("@x", "expected DATA@K/N")):
        with pytest.raises(ValueError, match=match):
            load_fold(f"{small_room}{bad}")
