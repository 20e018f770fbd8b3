"""``stdloc bench``: tables over many scenes and methods from one recipe (TOML).

* :mod:`stdloc.bench.recipe`: the recipe format and its validation.
* :mod:`stdloc.bench.run`: mapping each scene once, evaluating every method on the same
  queries, resumable, serially or on Ray (:mod:`stdloc.ray_engine`).
* :mod:`stdloc.bench.rows`: a cell's row and the ratios against the baseline.
* :mod:`stdloc.bench.stats`: per-query wins / losses and bootstrap intervals.
* :mod:`stdloc.bench.table`: the Markdown table and the recall-curve plot.
"""

from stdloc.bench.recipe import (
           MethodSpec,
           Recipe,
           RecipeError,
           SceneSpec,
           load_recipe,
           parse_recipe,
)
from stdloc.bench.run import BenchOptions, run_bench

__all__ = ["BenchOptions", "MethodSpec", "Recipe", "RecipeError", "SceneSpec", "load_recipe",
           "parse_recipe", "run_bench"]
