"""PocketDP3Config: the paper's defaults and errors that name what they got."""

import pytest
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig

from fixtures.configs import make_config
from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config


def test_defaults_are_the_papers_metaworld_settings():
    cfg = PocketDP3Config()
    assert (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps) == (16, 2, 8)
    assert (cfg.num_train_timesteps, cfg.num_inference_steps) == (100, 2)
    assert cfg.prediction_type == "sample" and cfg.clip_sample and cfg.beta_schedule == "squaredcos_cap_v2"
    assert (cfg.encoder_output_dim, cfg.timestep_embed_dim, cfg.mlp_ratio, cfg.num_blocks) == (64, 64, 4, 4)
    assert cfg.hidden_size == 64 and cfg.variant == "tiny"
    assert (cfg.ema_power, cfg.ema_max_decay, cfg.use_ema) == (0.75, 0.9999, True)
    opt = cfg.get_optimizer_preset()
    assert isinstance(opt, AdamWConfig)
    assert (opt.lr, tuple(opt.betas), opt.weight_decay) == (1e-4, (0.95, 0.999), 1e-8)
    sched = cfg.get_scheduler_preset()
    assert (sched.name, sched.num_warmup_steps) == ("cosine", 500)
    assert {k: v.value for k, v in cfg.normalization_mapping.items()}["STATE"] == "MIN_MAX"
    assert cfg.normalization_mapping["ACTION"].value == "MIN_MAX"
    assert cfg.observation_delta_indices == [-1, 0]
    assert cfg.action_delta_indices == list(range(-1, 15))
    assert cfg.drop_n_last_frames == 7


@pytest.mark.parametrize("variant,hidden", [("tiny", 64), ("base", 128)])
def test_variant_sets_hidden_size(variant, hidden):
    assert PocketDP3Config(variant=variant).hidden_size == hidden


def test_explicit_hidden_size_overrides_variant():
    assert PocketDP3Config(variant="base", hidden_size=96).hidden_size == 96


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"n_action_steps": 16}, "n_action_steps"),
        ({"horizon": 0}, "horizon"),
        ({"hidden_size": -1}, "hidden_size"),
        ({"num_blocks": 0}, "num_blocks"),
        ({"num_inference_steps": 0}, "num_inference_steps"),
        ({"num_inference_steps": 200}, "num_inference_steps"),
        ({"variant": "huge"}, "variant"),
        ({"prediction_type": "velocity"}, "prediction_type"),
        ({"pointnet_hidden_dims": ()}, "pointnet_hidden_dims"),
        ({"timestep_embed_dim": 63}, "timestep_embed_dim"),
    ],
)
def test_bad_values_fail_naming_what_they_got(kwargs, message):
    with pytest.raises(ValueError, match=message) as err:
        PocketDP3Config(**kwargs)
    assert "got" in str(err.value)


def test_missing_pointcloud_feature_is_named():
    cfg = PocketDP3Config(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (9,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    with pytest.raises(ValueError, match="observation.pointcloud.*got input features \\['observation.state'\\]"):
        cfg.validate_features()


def test_missing_action_feature_is_named():
    cfg = make_config()
    cfg.output_features = {}
    with pytest.raises(ValueError, match="`action` output feature"):
        cfg.validate_features()


def test_pointcloud_must_be_n_by_3():
    cfg = make_config()
    cfg.input_features["observation.pointcloud"] = PolicyFeature(FeatureType.STATE, (64, 2))
    with pytest.raises(ValueError, match="\\(64, 2\\)"):
        cfg.validate_features()


def test_color_flag_needs_extra_channels():
    cfg = make_config(use_pc_color=True)
    with pytest.raises(ValueError, match="use_pc_color"):
        cfg.validate_features()
