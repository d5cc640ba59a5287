"""Typed configuration: presets, YAML files, dotted overrides, strict keys and type coercion."""

import os
import subprocess
import sys
import warnings

import pytest
import yaml
from focused_stereo.errors import UserError
from focused_stereo.training.config import (
    ConfigError,
    TrainConfig,
    available_presets,
    config_from_dict,
    config_to_dict,
    config_to_yaml,
    load_config,
    save_config,
    updated_config,
)


def test_shipped_presets_load():
    assert available_presets() == ["cpu-small", "kitti2015-finetune", "paper-flyingthings3d"]
    for name in available_presets():
        assert isinstance(load_config(name), TrainConfig)


def test_paper_preset_is_the_papers_setup():
    cfg = load_config("paper-flyingthings3d")
    assert cfg.data.dataset == "flyingthings3d"
    assert cfg.data.crop == (384, 768)  # 768x384 in the paper's width x height
    assert cfg.data.val_resize == (576, 960)
    assert (cfg.optim.lr, cfg.optim.betas, cfg.optim.lr_decay) == (5e-5, (0.9, 0.999), 0.5)
    assert cfg.optim.milestones == [50_000, 100_000, 150_000]
    assert (cfg.train.batch_size, cfg.train.iterations) == (8, 170_000)
    assert (cfg.loss.name, cfg.loss.prior, cfg.loss.k, cfg.loss.a) == ("focused-l1", "power", 4, 5)
    assert (cfg.model.width, cfg.model.max_displacement) == (1.0, 40)


def test_kitti_preset_is_the_papers_finetuning():
    cfg = load_config("kitti2015-finetune")
    assert cfg.data.crop == (320, 1216) and cfg.data.val_resize == (375, 1280)
    assert cfg.train.batch_size == 6 and cfg.train.iterations == 60_000
    lr_after = cfg.optim.lr * cfg.optim.lr_decay
    assert cfg.optim.milestones == [50_000] and lr_after == pytest.approx(1e-5)


def test_overrides_are_coerced_to_the_field_types():
    cfg = load_config(
        "cpu-small",
        overrides=[
            "loss.gamma=0",  # int -> float
            "train.iterations=5e3",  # YAML string "5e3" -> int
            "optim.lr=2e-4",  # YAML string "2e-4" -> float
            "data.crop=[32, 64]",  # list -> tuple[int, int]
            "train.amp=yes",
            "data.root=/some/where",
            "train.init_from=null",
            "loss.weight_schedule=[[0, [1, 0, 0, 0, 0, 0, 0]]]",
        ],
    )
    assert cfg.loss.gamma == 0.0 and isinstance(cfg.loss.gamma, float)
    assert cfg.train.iterations == 5000 and isinstance(cfg.train.iterations, int)
    assert cfg.optim.lr == 2e-4
    assert cfg.data.crop == (32, 64)
    assert cfg.train.amp is True
    assert cfg.data.root == "/some/where"
    assert cfg.train.init_from is None
    assert cfg.loss.weight_schedule == [(0, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])]


@pytest.mark.parametrize(
    ("override", "fragment"),
    [
        ("loss.gama=1", "unknown config key 'loss.gama'; valid keys in loss: name, prior, gamma"),
        ("los.gamma=1", "unknown config key 'los.gamma'; valid keys in the config: data, model"),
        ("train.iterations=many", "config key 'train.iterations': expected int"),
        ("train.iterations=2.5", "config key 'train.iterations': expected int"),
        ("data.crop=[1, 2, 3]", "config key 'data.crop': expected 2 values"),
        ("train.amp=maybe", "config key 'train.amp': expected bool"),
        ("loss.a=3", "config key loss.k, loss.a: LinearVariance needs a > k"),
        ("loss.k=0", "config key loss.k, loss.a: LinearVariance needs k > 0"),
        ("loss.gamma=.inf", "config key loss.gamma: PowerPrior: gamma must be finite"),
        ("model.width=.inf", "config key 'model.width' must be finite, got inf"),
        ("optim.weight_decay=.nan", "config key 'optim.weight_decay' must be finite, got nan"),
        ("optim.betas=[0.9, .inf]", "config key 'optim.betas' must be finite"),
        ("loss.weight_schedule=[[0, [1.0, .inf]]]", "'loss.weight_schedule' must be finite"),
        ("loss.logit_penalty=-1", "config key loss.logit_penalty: FocusedL1 needs logit_penalty"),
        # finite in float64, but inf in the float32 loss: a torch error deep in the first step
        ("loss.logit_penalty=1e39", "config key loss.logit_penalty: FocusedL1: logit_penalty "
         "must be finite in float32"),
        ("loss.gamma=1e39", "config key loss.gamma: PowerPrior: gamma must be finite in float32"),
        # an int beyond float's range: OverflowError, not a ConfigError, before
        (f"loss.gamma=1{'0' * 400}", "config key 'loss.gamma': expected float, got 1000"),
        ("loss.gamma={a: 1, a: 2}", "line 1: key 'a' is given twice"),
        # PyYAML's own messages span several lines
        ("loss.gamma=[1, 2", "value is not valid YAML (line 1, column 6: expected ',' or ']'"),
        ("data.root=*x", "value is not valid YAML (line 1, column 1: found undefined alias 'x'"),
        # cpu-small trains on flying-shapes: the FlyingThings3D key is checked all the same
        ("data.render_pass=dirty", "config key 'data.render_pass' must be 'clean' or 'final'"),
        (("data.dataset=flyingthings3d", "data.difficulty=brutal"), "config key 'data.difficulty' "
         "must be a level in [0, 1] or one of easy, medium, hard, got 'brutal'"),
        ("data.difficulty=1.5", "config key 'data.difficulty' must be a level in [0, 1]"),
        ("train.device=tpu", "config key 'train.device' must be"),
        ("train.device=cuda:x", "config key 'train.device' must be"),
        ("train.seed=1234567890123456789012345", "config key 'train.seed' must be in [0, 2**63"),
        ("train.seed=-1", "config key 'train.seed' must be in [0, 2**63 - 1], got -1"),
        ("optim.milestones=[-5]", "config key 'optim.milestones' must be increasing steps >= 0"),
        ("optim.milestones=[10, 5]", "config key 'optim.milestones' must be increasing"),
        ("optim.milestones=[5, 5]", "config key 'optim.milestones' must be increasing"),
        ("optim.betas=[0.9, 1.0]", "config key 'optim.betas' must be in [0, 1), got (0.9, 1.0)"),
        ("optim.weight_decay=-0.1", "config key 'optim.weight_decay' must be >= 0, got -0.1"),
        ("data.holdout=-1", "config key 'data.holdout' must be >= 0, got -1"),
        ("data.crop=[96, 64]", "config key 'data.crop' must be within data.size [64, 128] for "
         "flying-shapes, got (96, 64)"),
        ("model.max_displacement=-1", "config key 'model.max_displacement' must be >= 0"),
        ("train.iterations=-1", "config key 'train.iterations' must be >= 0, got -1"),
        ("loss", "not of the form section.key=value"),
        ("loss=1", "config key 'loss' is a section"),
        ("loss.gamma.x=1", "is a value, not a section"),
    ],
)
def test_bad_overrides_name_the_key(override, fragment):
    with pytest.raises(ConfigError, match=None) as info:
        overrides = [override] if isinstance(override, str) else list(override)
        load_config("cpu-small", overrides=overrides)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, UserError)


@pytest.mark.parametrize(
    ("override", "value"),
    [
        # YAML 1.1 would read these as octal 8, base-60 90 and a date
        ("train.seed=010", 10),
        ("data.root=0755", "0755"),
        ("data.root=2024-01-01", "2024-01-01"),
        ("train.seed=0x10", 16),
        ("optim.lr=1.0e-3", 1e-3),
        # quoted: read exactly, not rounded through a float to 123456789012345680
        ("train.seed='123456789012345678'", 123456789012345678),
    ],
)
def test_yaml_1_1_number_forms_read_as_written(override, value):
    key, _ = override.split("=", 1)
    section, name = key.split(".")
    cfg = load_config("cpu-small", overrides=[override])
    assert getattr(getattr(cfg, section), name) == value


@pytest.mark.parametrize("override", ["train.iterations=1:30", "optim.lr=1:30.5"])
def test_base_60_numbers_are_refused(override):
    with pytest.raises(ConfigError, match=r"expected (int|float), got '1:30"):
        load_config("cpu-small", overrides=[override])


def test_a_crop_need_fit_data_size_only_for_flying_shapes():
    assert load_config("cpu-small", overrides=["data.crop=[64, 128]"]).data.crop == (64, 128)
    other = ["data.dataset=flyingthings3d", "data.crop=[384, 768]"]
    assert load_config("cpu-small", overrides=other).data.crop == (384, 768)


def test_largest_seed_is_accepted():
    assert load_config("cpu-small", overrides=[f"train.seed={2**63 - 1}"]).train.seed == 2**63 - 1


def test_zero_steps_and_zero_displacement_are_accepted():
    # 0 iterations: a run that only starts from init_from; 0 displacement: correlation at d = 0
    cfg = load_config("cpu-small", overrides=["train.iterations=0", "model.max_displacement=0"])
    assert (cfg.train.iterations, cfg.model.max_displacement) == (0, 0)


def test_unknown_preset_lists_the_available_ones():
    with pytest.raises(ConfigError) as info:
        load_config("cpu-smal")
    message = str(info.value)
    assert "unknown preset 'cpu-smal'" in message
    assert all(name in message for name in available_presets())


def test_a_yaml_syntax_error_gives_its_line_and_column_on_one_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("loss:\n  gamma: [1, 2\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == (f"{path}: not a readable YAML config (line 3, column 1: expected "
                               "',' or ']', but got '<stream end>' while parsing a flow sequence)")


def test_a_utf8_config_is_read_under_a_locale_without_its_characters(tmp_path):
    # A YAML file is UTF-8; under LANG=C with PYTHONUTF8=0 (ASCII) it was refused as "not a
    # readable YAML config", and a Latin-1 locale would have read a γ as two other characters.
    path = tmp_path / "config.yaml"
    path.write_text("loss:\n  name: focused-l1  # the focused loss, γ = 0.5\n  gamma: 0.5\n",
                    encoding="utf-8")
    script = ("import sys; from focused_stereo.training.config import load_config; "
              "print(load_config(sys.argv[1]).loss.gamma)")
    env = {**os.environ, "LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0",
           "PYTHONCOERCECLOCALE": "0"}
    process = subprocess.run([sys.executable, "-c", script, str(path)], env=env,
                             capture_output=True, text=True, timeout=120)
    assert process.returncode == 0, process.stderr[-2000:]
    assert process.stdout == "0.5\n"


def test_yaml_file_with_unknown_key_names_file_and_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("model:\n  widht: 0.5\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and "'model.widht'" in str(info.value)
    assert "valid keys in model: " in str(info.value)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        # PyYAML keeps the last copy: the first section's gamma would be lost without a word
        ("loss:\n  gamma: 0.0\ntrain:\n  iterations: 100\nloss:\n  k: 2.0\n",
         "line 5: key 'loss' is given twice (first on line 1)"),
        ("loss:\n  gamma: 0.0\n  gamma: 2.0\n", "line 3: key 'gamma' is given twice"),
    ],
)
def test_a_key_given_twice_is_refused_with_its_lines(tmp_path, text, fragment):
    path = tmp_path / "twice.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: ") and fragment in str(info.value)


def test_a_merge_key_is_read_as_yaml_defines_it(tmp_path):
    path = tmp_path / "merge.yaml"
    path.write_text("model:\n  <<: {width: 0.5, max_displacement: 8}\n  width: 0.25\n")
    cfg = load_config(path)
    assert (cfg.model.width, cfg.model.max_displacement) == (0.25, 8)  # its own key wins
    path.write_text("model:\n  <<: {width: 0.5}\n  width: 0.25\n  width: 0.3\n")
    with pytest.raises(ConfigError, match="line 4: key 'width' is given twice"):
        load_config(path)


def test_a_section_that_is_not_a_mapping_is_named(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("model: 3\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert "'model' must be a mapping of keys to values, got 3" in str(info.value)


def test_missing_yaml_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "absent.yaml")


def test_partial_yaml_keeps_defaults(tmp_path):
    path = tmp_path / "partial.yaml"
    path.write_text("loss:\n  gamma: 2\nmodel:\n")
    cfg = load_config(path, overrides=["model.width=0.5"])
    assert cfg.loss.gamma == 2.0 and cfg.model.width == 0.5
    assert cfg.optim == TrainConfig().optim


def test_save_and_load_round_trip(tmp_path):
    cfg = load_config("kitti2015-finetune", overrides=["data.root=/data/kitti", "loss.gamma=0.5"])
    path = tmp_path / "config.yaml"
    save_config(cfg, path)
    assert load_config(path) == cfg
    assert config_from_dict(yaml.safe_load(path.read_text())) == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_weight_schedule_is_validated():
    with pytest.raises(ConfigError, match="starting at step 0"):
        load_config("cpu-small", overrides=["loss.weight_schedule=[[5, [1, 0, 0, 0, 0, 0, 0]]]"])
    with pytest.raises(ConfigError, match="increasing step order"):
        load_config(
            "cpu-small",
            overrides=[
                "loss.weight_schedule=[[0, [1, 0, 0, 0, 0, 0, 0]], [0, [1, 0, 0, 0, 0, 0, 0]]]"
            ],
        )
    with pytest.raises(ConfigError, match="not all 0"):
        load_config("cpu-small", overrides=["loss.weight_schedule=[[0, [0, 0, 0, 0, 0, 0, 0]]]"])


def test_renamed_optim_gamma_is_read_as_lr_decay_with_a_deprecation_warning(tmp_path):
    path = tmp_path / "old.yaml"
    path.write_text("optim:\n  gamma: 0.25\n")
    renamed = r"old\.yaml: config key 'optim\.gamma' is deprecated, use 'optim\.lr_decay'"
    with pytest.warns(DeprecationWarning, match=renamed):
        assert load_config(path).optim.lr_decay == 0.25
    with pytest.warns(DeprecationWarning, match=r"'optim\.gamma=0\.3'.*use 'optim\.lr_decay'"):
        assert load_config("cpu-small", overrides=["optim.gamma=0.3"]).optim.lr_decay == 0.3
    # An override of the new key wins over the old key of the file, as over any file value.
    with pytest.warns(DeprecationWarning):
        assert load_config(path, overrides=["optim.lr_decay=0.5"]).optim.lr_decay == 0.5
    path.write_text("optim:\n  gamma: 0.25\n  lr_decay: 0.5\n")
    with pytest.warns(DeprecationWarning), pytest.raises(ConfigError, match="give one"):
        load_config(path)
    assert not hasattr(TrainConfig().optim, "gamma")


def test_configs_inside_checkpoints_read_the_old_key_silently():
    old = config_to_dict(load_config("cpu-small"))
    old["optim"]["gamma"] = old["optim"].pop("lr_decay")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert config_from_dict(old, saved=True) == load_config("cpu-small")
    with pytest.warns(DeprecationWarning):
        config_from_dict(old)


def test_updated_config_checks_values_as_a_file_does():
    cfg = load_config("cpu-small")
    new = updated_config(cfg, data={"crop": [32, 48]}, optim={"lr": 1}, loss={"gamma": 0})
    assert new.data.crop == (32, 48) and new.optim.lr == 1.0 and new.loss.gamma == 0.0
    assert isinstance(new.optim.lr, float) and cfg.data.crop is None  # cfg itself unchanged
    assert updated_config(cfg) == cfg
    with pytest.raises(ConfigError, match="unknown config key 'loss.gama'"):
        updated_config(cfg, loss={"gama": 1.0})
    with pytest.raises(ConfigError, match="PowerPrior: gamma must be finite"):
        updated_config(cfg, loss={"gamma": float("inf")})
    with pytest.raises(ConfigError, match="'optim.lr_decay' must be finite and > 0"):
        updated_config(cfg, optim={"lr_decay": 0.0})


def test_cpu_small_is_the_default_budgets_pretraining():
    """The preset is the one source of the demo's model, data and optimiser: the default budget's
    pretraining is the preset itself (its milestones and weight schedule re-timed to the same
    2300 steps land where the file has them), without periodic validation and checkpoints."""
    from focused_stereo.reproduce import CPU_BUDGETS

    preset = load_config("cpu-small")
    pretraining = CPU_BUDGETS["default"].config(pretrain=True)
    assert pretraining == updated_config(preset, train={"val_every": 0, "ckpt_every": 0})
    finetuning = CPU_BUDGETS["default"].config(iterations=100, test_images=4, device="cpu")
    assert finetuning.optim.milestones == [60, 85] and finetuning.optim.lr == 5e-4
    assert [step for step, _ in finetuning.loss.weight_schedule] == [0, 60]
    assert (finetuning.data.val_length, finetuning.data.val_limit) == (4, 4)
    assert finetuning.model == preset.model and finetuning.train.device == "cpu"


def test_checkpoint_configs_written_before_the_hidden_head_read_as_single_conv_heads():
    old = config_to_dict(load_config("cpu-small"))
    del old["model"]["confidence_hidden"]
    assert config_from_dict(old, saved=True).model.confidence_hidden == 0
    # a user's file without the key gets today's default
    assert config_from_dict(old).model.confidence_hidden == TrainConfig().model.confidence_hidden
    assert TrainConfig().model.confidence_hidden > 0



@pytest.mark.parametrize("text", ["1.10", "0x10", "1_000", "1.", "1.0e+3"])
def test_a_text_key_keeps_a_number_as_it_was_written(tmp_path, text):
    # YAML reads these as numbers, whose spelling ("1.1", "16") named another folder.
    assert load_config("cpu-small", overrides=[f"data.root={text}"]).data.root == text
    path = tmp_path / "c.yaml"
    path.write_text(f"data:\n  root: {text}\n  difficulty: 0.50\ntrain:\n  seed: 0x10\n")
    cfg = load_config(path)
    assert cfg.data.root == text and cfg.data.difficulty == "0.50"
    assert cfg.train.seed == 16 and type(cfg.train.seed) is int  # not the reader's subclass
    assert yaml.safe_load(config_to_yaml(cfg))["data"]["root"] == text
