"""Benchmark recipes: which scenes, mapped how, localized by which methods (a TOML file).

A recipe (``stdloc bench RECIPE.toml``; examples in the repository's ``recipes/``)::

    [bench]
    name = "realdata"          # title of the table (default: the file's stem)
    baseline = "sift-pnp"      # the method the ratios are taken against (optional)
    threads = 0                # torch threads per job; 0: this machine's default

    [[scenes]]
    name = "temple-ring"
    path = "../../shared/realdata/temple-ring"   # relative to the recipe file
    format = "auto"            # auto, colmap, 7scenes, cambridge, blender, synthetic
    split = "test"             # the query split
    # clahe = false, masks_dir = "...", undistort_dir = "...", max_queries = 10,
    # scene_radius = 0.1, gpus = 0
    # folds = 5                # cross-validate: 5 maps, each without a fifth of the photos,
    #                          # those its queries (stdloc.bench.folds; split is then unused)
    # map_dir = "maps/temple"  # a map built before (used as it is, instead of [scenes.map])
    [scenes.map]               # mapping (stdloc map): a preset and overrides
    preset = "cpu-fast"        # the default (stdloc.mapping.config.DEFAULT_PRESET)
    longest_edge = 320
    # init = "triangulate", background = [0, 0, 0]
    # gaussians = {steps = 500}, landmarks = {...}, detector = {steps = 100}

    [[scenes]]
    name = "room"
    synthetic = {kind = "room"}          # generated into OUTPUT/data/room instead of a path
                                         # (kind room or object; other keys: its config)

    [[methods]]
    name = "stdloc"
    kind = "stdloc"
    localizer = {iterations = 1, fine_longest_edge = 320}   # LocalizerConfig.from_options
    # map = {gaussians = {steps = 2000}}  # an ablation with other mapping settings

    [[methods]]
    name = "sift-pnp"
    kind = "sift-pnp"
    # baseline = {retrieval_top_k = 10}   # SiftPnPConfig fields

Every error names the file, the entry and the field, and what was expected.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stdloc.configs import MAP_STAGE_TABLES, MAP_TABLE_KEYS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["METHOD_KINDS", "MethodSpec", "Recipe", "RecipeError", "SceneSpec", "load_recipe",
           "parse_recipe"]

#: What a method entry can run.
METHOD_KINDS = ("stdloc", "sift-pnp")
_FORMATS = ("auto", "colmap", "7scenes", "cambridge", "blender", "synthetic")
_SYNTHETIC = ("room", "object")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


class RecipeError(ValueError):
    """A recipe that cannot be run: names the file, the entry and the field."""


@dataclass(frozen=True)
class SceneSpec:
    """One scene of a recipe (module docstring for the fields).

    ``path`` is absolute (resolved against the recipe's folder) or None for a ``synthetic``
    scene; ``map`` holds the mapping keys as written.
    """

    name: str
    path: Path | None = None
    synthetic: dict[str, Any] | None = None
    format: str = "auto"
    split: str = "test"
    clahe: bool = False
    masks_dir: Path | None = None
    undistort_dir: Path | None = None
    max_queries: int | None = None
    scene_radius: float | None = None
    gpus: float = 0.0
    map: dict[str, Any] = field(default_factory=dict)
    map_dir: Path | None = None
    folds: int = 1


@dataclass(frozen=True)
class MethodSpec:
    """One method of a recipe: ``kind`` with its settings.

    ``localizer``: :meth:`stdloc.localize.LocalizerConfig.from_options` keys (stdloc);
    ``baseline``: :class:`stdloc.baselines.SiftPnPConfig` fields (sift-pnp); ``map``:
    mapping overrides on top of each scene's (stdloc; such a method gets its own maps).
    """

    name: str
    kind: str
    localizer: dict[str, Any] = field(default_factory=dict)
    baseline: dict[str, Any] = field(default_factory=dict)
    map: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Recipe:
    """A parsed recipe: its scenes and methods, in the file's order."""

    name: str
    scenes: tuple[SceneSpec, ...]
    methods: tuple[MethodSpec, ...]
    baseline: str | None = None
    threads: int = 0
    source: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (paths as strings)."""
        def plain(v: Any) -> Any:
            if isinstance(v, Path):
                return str(v)
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [plain(x) for x in v]
            return v

        return plain(dataclasses.asdict(self))


class _Reader:
    """Typed field access with errors that name ``file: entry.field``."""

    def __init__(self, file: str, where: str, table: Any) -> None:
        self.file, self.where = file, where
        if not isinstance(table, Mapping):
            self.fail("", "a table", table)
        self.table = dict(table)

    def fail(self, key: str, expected: str, got: Any) -> None:
        at = f"{self.where}.{key}" if key else self.where
        raise RecipeError(f"{self.file}: {at}: expected {expected}, got {got!r}")

    def get(self, key: str, kinds: type | tuple[type, ...], expected: str,
            default: Any = None, required: bool = False) -> Any:
        if key not in self.table:
            if required:
                raise RecipeError(f"{self.file}: {self.where}: missing field {key!r} "
                                  f"({expected})")
            return default
        value = self.table[key]
        bad_bool = isinstance(value, bool) and bool not in (
            kinds if isinstance(kinds, tuple) else (kinds,))
        if not isinstance(value, kinds) or bad_bool:
            self.fail(key, expected, value)
        return value

    def check_keys(self, valid: tuple[str, ...]) -> None:
        unknown = sorted(set(self.table) - set(valid))
        if unknown:
            raise RecipeError(f"{self.file}: {self.where}: unknown fields {unknown}; valid: "
                              f"{list(valid)}")


def _name(r: _Reader, seen: set[str]) -> str:
    name = r.get("name", str, "a name (letters, digits, _ . + -)", required=True)
    if not _NAME.match(name):
        r.fail("name", "letters, digits, _ . + - (a folder name)", name)
    if name in seen:
        r.fail("name", "a name not used before in the recipe", name)
    seen.add(name)
    return name


def _map_table(r: _Reader, key: str) -> dict[str, Any]:
    table = r.get(key, dict, "a table of mapping settings", default={})
    m = _Reader(r.file, f"{r.where}.{key}", table)
    m.check_keys(MAP_TABLE_KEYS)
    m.get("preset", str, "a preset name (cpu-quick, cpu-real, cpu-fast, paper)")
    m.get("longest_edge", int, "a positive integer")
    m.get("init", str, "auto, dataset, triangulate or random")
    bg = m.get("background", list, "[r, g, b] in [0, 1]")
    if bg is not None and (len(bg) != 3 or not all(isinstance(x, (int, float)) for x in bg)):
        m.fail("background", "[r, g, b] in [0, 1]", bg)
    for stage in MAP_STAGE_TABLES:
        m.get(stage, dict, f"a table of {stage} config fields")
    return dict(table)


def _scene(file: str, i: int, table: Any, root: Path, seen: set[str]) -> SceneSpec:
    r = _Reader(file, f"scenes[{i}]", table)
    r.check_keys(("name", "path", "synthetic", "format", "split", "clahe", "masks_dir",
                  "undistort_dir", "max_queries", "scene_radius", "gpus", "map", "map_dir",
                  "folds"))
    name = _name(r, seen)
    path = r.get("path", str, "a dataset folder (relative to the recipe)")
    synthetic = r.get("synthetic", dict, "a table {kind = 'room' | 'object', ...}")
    if (path is None) == (synthetic is None):
        raise RecipeError(f"{file}: scenes[{i}] ({name}): give exactly one of 'path' and "
                          "'synthetic'")
    if synthetic is not None and synthetic.get("kind") not in _SYNTHETIC:
        r.fail("synthetic.kind", " or ".join(_SYNTHETIC), synthetic.get("kind"))
    fmt = r.get("format", str, " | ".join(_FORMATS), default="auto")
    if fmt not in _FORMATS:
        r.fail("format", " | ".join(_FORMATS), fmt)
    masks = r.get("masks_dir", str, "a folder (relative to the recipe)")
    undistort = r.get("undistort_dir", str, "a folder (relative to the recipe)")
    max_q = r.get("max_queries", int, "a positive integer")
    if max_q is not None and max_q < 1:
        r.fail("max_queries", "a positive integer", max_q)
    radius = r.get("scene_radius", (int, float), "a positive number")
    map_dir = r.get("map_dir", str, "a complete stdloc map folder (relative to the recipe)")
    if map_dir is not None and "map" in r.table:
        raise RecipeError(f"{file}: scenes[{i}] ({name}): give 'map_dir' (a map built "
                          "before) or [scenes.map] (settings to build one), not both")
    gpus = r.get("gpus", (int, float), "a number of GPUs >= 0", default=0)
    if gpus < 0:
        r.fail("gpus", "a number of GPUs >= 0", gpus)
    folds = r.get("folds", int, "a number of folds >= 1", default=1)
    if folds < 1:
        r.fail("folds", "a number of folds >= 1", folds)
    if folds > 1 and map_dir is not None:
        raise RecipeError(f"{file}: scenes[{i}] ({name}): 'folds' needs a map per fold; give "
                          "[scenes.map] instead of 'map_dir'")
    return SceneSpec(
        name=name, path=None if path is None else (root / path).resolve(),
        synthetic=None if synthetic is None else dict(synthetic), format=fmt,
        split=r.get("split", str, "a split name", default="test"),
        clahe=r.get("clahe", bool, "true or false", default=False),
        masks_dir=None if masks is None else (root / masks).resolve(),
        undistort_dir=None if undistort is None else (root / undistort).resolve(),
        max_queries=max_q, scene_radius=None if radius is None else float(radius),
        gpus=float(gpus), map=_map_table(r, "map"),
        map_dir=None if map_dir is None else (root / map_dir).resolve(), folds=folds)


def _method(file: str, i: int, table: Any, seen: set[str]) -> MethodSpec:
    r = _Reader(file, f"methods[{i}]", table)
    r.check_keys(("name", "kind", "localizer", "baseline", "map"))
    name = _name(r, seen)
    kind = r.get("kind", str, " | ".join(METHOD_KINDS), default=name)
    if kind not in METHOD_KINDS:
        r.fail("kind", " | ".join(METHOD_KINDS), kind)
    localizer = r.get("localizer", dict, "a table of localizer options", default={})
    baseline = r.get("baseline", dict, "a table of SiftPnPConfig fields", default={})
    if kind != "stdloc" and (localizer or "map" in r.table):
        raise RecipeError(f"{file}: methods[{i}] ({name}): 'localizer' and 'map' apply to "
                          "kind 'stdloc' only")
    if kind != "sift-pnp" and baseline:
        raise RecipeError(f"{file}: methods[{i}] ({name}): 'baseline' applies to kind "
                          "'sift-pnp' only")
    _check_configs(file, f"methods[{i}]", kind, localizer, baseline)
    return MethodSpec(name, kind, dict(localizer), dict(baseline), _map_table(r, "map"))


def _check_configs(file: str, where: str, kind: str, localizer: dict[str, Any],
                   baseline: dict[str, Any]) -> None:
    """Build the method's configs once now, so a bad value fails before any work."""
    from stdloc.baselines import SiftPnPConfig
    from stdloc.localize import LocalizerConfig

    try:
        if kind == "stdloc":
            LocalizerConfig.from_options(localizer)
        else:
            SiftPnPConfig.from_dict(baseline)
    except (TypeError, ValueError) as err:
        raise RecipeError(f"{file}: {where}: {err}") from None


def parse_recipe(text: str, file: str = "<recipe>", root: Path | None = None) -> Recipe:
    """A :class:`Recipe` from TOML ``text``; relative paths resolve against ``root``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise RecipeError(f"{file}: not valid TOML: {err}") from None
    top = _Reader(file, "recipe", data)
    top.check_keys(("bench", "scenes", "methods"))
    bench = _Reader(file, "bench", data.get("bench", {}))
    bench.check_keys(("name", "baseline", "threads"))
    root = Path.cwd() if root is None else root
    scenes_in = top.get("scenes", list, "an array of [[scenes]] tables", required=True)
    methods_in = top.get("methods", list, "an array of [[methods]] tables", required=True)
    if not scenes_in or not methods_in:
        raise RecipeError(f"{file}: a recipe needs at least one [[scenes]] and one "
                          "[[methods]] entry")
    seen_s: set[str] = set()
    seen_m: set[str] = set()
    scenes = tuple(_scene(file, i, t, root, seen_s) for i, t in enumerate(scenes_in))
    methods = tuple(_method(file, i, t, seen_m) for i, t in enumerate(methods_in))
    baseline = bench.get("baseline", str, "the name of one of the methods")
    if baseline is not None and baseline not in seen_m:
        bench.fail("baseline", f"one of the methods {sorted(seen_m)}", baseline)
    threads = bench.get("threads", int, "an integer >= 0 (0: this machine's default)",
                        default=0)
    if threads < 0:
        bench.fail("threads", "an integer >= 0", threads)
    name = bench.get("name", str, "a title", default=Path(file).stem)
    return Recipe(name, scenes, methods, baseline, threads, None)


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate the recipe file ``path`` (module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recipe file")
    recipe = parse_recipe(path.read_text(encoding="utf-8"), str(path), path.parent.resolve())
    return dataclasses.replace(recipe, source=path.resolve())
