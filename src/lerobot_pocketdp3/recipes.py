"""Named training recipes: a batch size and ``--policy.*`` flags for lerobot-train, on top of the config's defaults.

The config's defaults are the paper's (learning rate 1e-4, cosine schedule, 500 warm-up steps, EMA power 0.75 at
batch 128) and a recipe never changes them: it is only flags on the command line, so a checkpoint trained with one
loads and runs like any other and its ``config.json`` records the values it used.

* ``paper``: the defaults, for the paper's protocol (3000 epochs) and for comparisons with published numbers;
* ``cpu``: the leading setting of the CPU recipe search (``benchmarks/recipe.py``, which compares settings at a fixed
  budget of training samples per run, about a quarter of an hour each on a 2-core CPU): a ten times larger learning
  rate with a short warm-up, which learns in fewer samples. Prefer it for budgets far below the paper's, where
  success during training matters (short runs, early stopping); its standing is in ``benchmarks/results/recipe_*``.

Command line, for shell scripts::

    python -m lerobot_pocketdp3.recipes flags cpu             # --policy.optimizer_lr=... (the policy flags)
    python -m lerobot_pocketdp3.recipes batch-and-flags cpu   # 128 --policy.optimizer_lr=... (one call for both)
    python -m lerobot_pocketdp3.recipes list                  # every recipe with what it is for
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping
from types import MappingProxyType

__all__ = ["RECIPES", "TrainingRecipe", "recipe"]


@dataclasses.dataclass(frozen=True)
class TrainingRecipe:
    """One named recipe.

    Args:
        name: What the command line and the examples' ``RECIPE=`` call it.
        batch_size: lerobot-train's ``--batch_size`` it was chosen at.
        policy: ``PocketDP3Config`` field -> value, passed as ``--policy.<field>=<value>``; every key must be a
            field of the config (checked by the tests, so a recipe can never set a key that does nothing).
        about: One line for ``list`` and the README.
    """

    name: str
    batch_size: int
    policy: Mapping[str, str]
    about: str

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"a recipe's batch size must be >= 1, got {self.batch_size=} for {self.name!r}")
        object.__setattr__(self, "policy", MappingProxyType(dict(self.policy)))

    def flags(self) -> list[str]:
        """The ``--policy.*`` flags of the recipe (the batch size is separate: callers often set their own)."""
        return [f"--policy.{key}={value}" for key, value in self.policy.items()]


RECIPES: Mapping[str, TrainingRecipe] = MappingProxyType(
    {
        r.name: r
        for r in (
            TrainingRecipe("paper", 128, {}, "the config's defaults (the paper's): lr 1e-4, 500 warm-up steps"),
            TrainingRecipe(
                "cpu",
                128,
                {"optimizer_lr": "1e-3", "scheduler_warmup_steps": "100"},
                "lr 1e-3 with 100 warm-up steps: learns in fewer samples, for short CPU runs",
            ),
        )
    }
)


def recipe(name: str) -> TrainingRecipe:
    """The recipe called ``name``; one error naming the choices otherwise."""
    try:
        return RECIPES[name]
    except KeyError:
        raise ValueError(f"unknown training recipe {name!r}; choose from {sorted(RECIPES)}") from None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="PocketDP3's named training recipes, as lerobot-train flags")
    sub = parser.add_subparsers(dest="command", required=True)
    for command, text in (
        ("flags", "the recipe's --policy.* flags on one line"),
        ("batch-and-flags", "its batch size, then its flags, on one line"),
    ):
        sub.add_parser(command, help=text).add_argument("name", help=f"one of {sorted(RECIPES)}")
    sub.add_parser("list", help="every recipe with what it is for")
    args = parser.parse_args(argv)
    if args.command == "list":
        for r in RECIPES.values():
            print(f"{r.name}: batch {r.batch_size}, {' '.join(r.flags()) or '(defaults)'}  # {r.about}")
        return
    try:
        chosen = recipe(args.name)
    except ValueError as e:
        parser.error(str(e))
    words = chosen.flags() if args.command == "flags" else [str(chosen.batch_size), *chosen.flags()]
    print(" ".join(words))


if __name__ == "__main__":
    main()
