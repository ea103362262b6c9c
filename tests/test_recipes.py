"""The named training recipes: every key a config field that lerobot-train's parser sets, the paper recipe the
config's defaults, the cpu recipe the recipe search's winner, and the command line the examples call."""

import dataclasses
import subprocess
import sys

import draccus
import pytest

from benchmarks import recipe as search
from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config
from lerobot_pocketdp3.recipes import RECIPES, TrainingRecipe, main, recipe


@pytest.mark.parametrize("name", list(RECIPES))
def test_a_recipes_flags_set_the_config_fields_they_name(name):
    chosen = RECIPES[name]
    fields = {f.name for f in dataclasses.fields(PocketDP3Config)}
    assert set(chosen.policy) <= fields, set(chosen.policy) - fields
    # the flags as lerobot-train's parser (draccus) reads them, without the --policy. prefix of the nesting
    cfg = draccus.parse(PocketDP3Config, args=[f.replace("--policy.", "--", 1) for f in chosen.flags()])
    default = PocketDP3Config()
    for key, value in chosen.policy.items():
        assert getattr(cfg, key) == type(getattr(default, key))(float(value)), key
    untouched = fields - set(chosen.policy) - {"pretrained_path"}
    assert {k: getattr(cfg, k) for k in untouched} == {k: getattr(default, k) for k in untouched}


def test_the_paper_recipe_is_the_config_defaults_and_they_are_the_papers():
    assert RECIPES["paper"].flags() == [] and RECIPES["paper"].batch_size == 128
    cfg = PocketDP3Config()
    assert (cfg.optimizer_lr, cfg.scheduler_warmup_steps, cfg.scheduler_name) == (1e-4, 500, "cosine")
    assert (cfg.use_ema, cfg.ema_power) == (True, 0.75)


@pytest.mark.parametrize(("name", "setting"), list(search.SHIPPED.items()))
def test_a_shipped_recipe_is_the_search_setting_it_came_from(name, setting):
    assert RECIPES[name].flags() == list(search.SETTINGS[setting].flags)
    assert RECIPES[name].batch_size == search.SETTINGS[setting].batch_size


def test_the_cpu_recipe_raises_the_learning_rate_and_shortens_the_warm_up():
    cpu = RECIPES["cpu"].policy
    assert float(cpu["optimizer_lr"]) > PocketDP3Config().optimizer_lr
    assert int(cpu["scheduler_warmup_steps"]) < PocketDP3Config().scheduler_warmup_steps


def test_an_unknown_recipe_or_a_bad_batch_is_one_clear_error():
    with pytest.raises(ValueError, match=r"unknown training recipe 'fast'; choose from \['cpu', 'paper'\]"):
        recipe("fast")
    with pytest.raises(ValueError, match="batch size must be >= 1, got self.batch_size=0"):
        TrainingRecipe("x", 0, {}, "")
    with pytest.raises(TypeError):
        RECIPES["cpu"].policy["optimizer_lr"] = "1"  # read-only, so no caller can change a shipped recipe


@pytest.mark.parametrize(
    ("argv", "printed"),
    [
        (["flags", "cpu"], "--policy.optimizer_lr=1e-3 --policy.scheduler_warmup_steps=100"),
        (["batch-and-flags", "cpu"], "128 --policy.optimizer_lr=1e-3 --policy.scheduler_warmup_steps=100"),
        (["batch-and-flags", "paper"], "128"),
        (["flags", "paper"], ""),
    ],
)
def test_the_command_line_prints_what_the_examples_read(argv, printed, capsys):
    main(argv)
    assert capsys.readouterr().out == printed + "\n"


def test_the_command_line_lists_every_recipe_and_refuses_an_unknown_one(capsys):
    main(["list"])
    listed = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in listed] == list(RECIPES)
    done = subprocess.run(
        [sys.executable, "-m", "lerobot_pocketdp3.recipes", "flags", "fast"], capture_output=True, text=True
    )
    assert done.returncode == 2 and "unknown training recipe 'fast'" in done.stderr and not done.stdout
