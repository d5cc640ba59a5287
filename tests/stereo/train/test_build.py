"""Registries: names resolve or fail listing the known ones; datasets follow the config."""

import pytest
import torch
from focused_stereo.errors import ConfigError, DatasetError
from focused_stereo.training.build import (
    available_datasets,
    available_losses,
    available_models,
    available_priors,
    available_test_sets,
    build_dataset,
    build_loss,
    build_model,
    build_test_set,
    settings_of_test_set,
    trained_pairs,
    uses_confidence,
)
from focused_stereo.training.config import load_config, updated_config

from focused_loss import FocusedL1, FocusedL2, MaskedL1, MultiScaleLoss


def test_registries_list_their_names():
    assert available_models() == ["dispfullnet"]
    assert available_losses() == ["focused-l1", "focused-l2", "l1"]
    assert available_priors() == ["beta", "power", "uniform"]
    assert available_datasets() == ["flying-shapes", "flyingthings3d", "kitti2015"]


@pytest.mark.parametrize(
    ("override", "key", "build"),
    [
        ("loss.name=huber", "loss.name", build_loss),
        ("loss.prior=gauss", "loss.prior", build_loss),
        # the baseline does not use it, but would save it in its run's config
        ("loss.name=l1 loss.prior=gauss", "loss.prior", build_loss),
        ("model.name=raft", "model.name", build_model),
        ("data.dataset=sintel", "data.dataset", lambda cfg: build_dataset(cfg, "train")),
    ],
)
def test_unknown_names_list_the_available_ones(tiny_config, override, key, build):
    with pytest.raises(ConfigError, match=key) as info:
        build(tiny_config(*override.split()))
    assert "\n" not in str(info.value)


def test_losses_and_confidence_heads(tiny_config):
    for name, inner, confidence in [
        ("l1", MaskedL1, False),
        ("focused-l1", FocusedL1, True),
        ("focused-l2", FocusedL2, True),
    ]:
        cfg = tiny_config(f"loss.name={name}", "loss.prior=beta", "loss.alpha=3.0")
        loss = build_loss(cfg)
        assert isinstance(loss, MultiScaleLoss) and isinstance(loss.loss, inner)
        assert loss.weights == tuple(cfg.loss.weight_schedule[0][1])
        assert uses_confidence(cfg) is confidence
        assert build_model(cfg).confidence is confidence


def test_focused_loss_gets_the_configured_parameters(tiny_config):
    loss = build_loss(tiny_config("loss.gamma=2.0", "loss.k=2.0", "loss.a=3.0")).loss
    assert (loss.prior.gamma, loss.variance.k, loss.variance.a) == (2.0, 2.0, 3.0)


def test_weight_count_must_match_the_model(tiny_config):
    with pytest.raises(ConfigError, match="needs 7 weights"):
        build_loss(tiny_config("loss.weight_schedule=[[0, [1.0, 0.5]]]"))


def test_model_initialisation_follows_the_generator(tiny_config):
    cfg = tiny_config()
    a = build_model(cfg, generator=torch.Generator().manual_seed(3)).state_dict()
    b = build_model(cfg, generator=torch.Generator().manual_seed(3)).state_dict()
    c = build_model(cfg, generator=torch.Generator().manual_seed(4)).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["conv1.0.weight"], c["conv1.0.weight"])


def test_train_crop_and_validation_resize(tiny_config):
    cfg = tiny_config("data.crop=[32, 48]", "data.val_resize=[48, 80]", "data.photometric=true")
    train_set, val_set = build_dataset(cfg, "train"), build_dataset(cfg, "val")
    assert len(train_set) == 16 and len(val_set) == 2
    assert train_set[0].left.shape == (3, 32, 48)
    assert val_set[0].disparity.shape == (1, 48, 80)
    first = train_set[5].left
    assert torch.equal(first, train_set[5].left)  # same epoch, same augmentation
    train_set.set_epoch(1)
    assert not torch.equal(first, train_set[5].left)  # next epoch, new crop / colours


def test_holdout_and_val_limit(tiny_config):
    cfg = tiny_config("data.holdout=4")
    train_set, val_set = build_dataset(cfg, "train"), build_dataset(cfg, "val")
    assert len(train_set) == 12 and list(val_set.indices) == [12, 13, 14, 15]
    assert val_set.dataset.split == "train"  # held out of the training split
    assert len(build_dataset(tiny_config("data.holdout=4", "data.val_limit=3"), "val")) == 3
    with pytest.raises(ConfigError, match="data.holdout"):
        build_dataset(tiny_config("data.holdout=16"), "train")


@pytest.mark.parametrize(
    ("name", "split"), [("flyingthings3d", "train"), ("kitti2015", "training")]
)
def test_real_datasets_need_a_root_with_their_layout(tiny_config, tmp_path, name, split):
    cfg = tiny_config(f"data.dataset={name}", f"data.train_split={split}")
    with pytest.raises(DatasetError, match=f"dataset '{name}' needs a folder: set data.root"):
        build_dataset(cfg, "train")
    with pytest.raises(FileNotFoundError, match="Expected layout"):
        build_dataset(
            tiny_config(
                f"data.dataset={name}", f"data.train_split={split}", f"data.root={tmp_path}"
            ),
            "train",
        )


def test_bad_split_is_a_one_line_dataset_error(tiny_config):
    with pytest.raises(
        DatasetError, match="dataset 'flying-shapes' \\(split 'valid'\\): split must"
    ) as info:
        build_dataset(tiny_config("data.train_split=valid"), "train")
    assert "\n" not in str(info.value)


def test_one_registry_serves_training_and_test_sets(tmp_path):
    # Every trainable dataset is a test set too; Middlebury 2014 is only tested on.
    assert set(available_datasets()) < set(available_test_sets())
    assert set(available_test_sets()) - set(available_datasets()) == {"middlebury2014"}
    cfg = load_config("cpu-small", overrides=["data.size=[32, 64]", "data.val_length=3"])
    test_set = build_test_set("flying-shapes", None, cfg)
    assert len(test_set) == 3
    assert torch.equal(test_set[0].disparity,
                       build_dataset(updated_config(cfg, data={"val_split": "test"}),
                                     "val")[0].disparity)
    with pytest.raises(ConfigError, match="unknown data.dataset 'middlebury2014'"):
        build_dataset(load_config("cpu-small", overrides=["data.dataset=middlebury2014"]), "train")
    with pytest.raises(DatasetError, match="needs its folder"):
        build_test_set("kitti2015", None, cfg)
    with pytest.raises(DatasetError, match="is not a folder"):
        build_test_set("kitti2015", tmp_path / "missing", cfg)


def test_flying_shapes_validates_on_scenes_it_neither_trains_nor_tests_on(tiny_config,
                                                                          tmp_path):
    # What training monitors must not be the test that evaluate reports afterwards.
    cfg = tiny_config("data.val_length=3")
    val_set, test_set = build_dataset(cfg, "val"), build_test_set("flying-shapes", None, cfg)
    train_set = build_dataset(cfg, "train")
    assert [val_set[i].meta["name"] for i in range(3)] == ["val/000000", "val/000001",
                                                           "val/000002"]
    for i in range(3):
        assert not torch.equal(val_set[i].disparity, test_set[i].disparity)
        assert not torch.equal(val_set[i].disparity, train_set[i].disparity)
    # FlyingThings3D has no validation split: it still validates on its test pairs.
    ft3d = tiny_config("data.dataset=flyingthings3d", f"data.root={tmp_path}")
    with pytest.raises(FileNotFoundError, match="frames_cleanpass/TEST does not exist"):
        build_dataset(ft3d, "val")


@pytest.mark.parametrize("splits", [("data.train_split=val",),
                                    ("data.train_split=test", "data.val_split=test")])
def test_validating_on_the_training_split_is_refused(tiny_config, splits):
    # The first val_length training scenes would be validated on: the fit, not held-out error.
    with pytest.raises(ConfigError, match="data.val_split '(val|test)' is the split training"):
        build_dataset(tiny_config(*splits), "val")
    assert len(build_dataset(tiny_config(*splits, "data.holdout=4"), "val")) == 4


def test_a_kitti_test_set_leaves_out_the_pairs_a_checkpoint_trained_on(tiny_config, tmp_path,
                                                                        sparse_kitti):
    sparse_kitti(tmp_path, 5, size=(8, 16))
    kitti = ["data.dataset=kitti2015", f"data.root={tmp_path}", "data.train_split=training"]
    finetuned = tiny_config(*kitti, "data.holdout=2")
    pretrained = tiny_config()  # FlyingShapes: never saw a KITTI pair
    assert trained_pairs("kitti2015", finetuned, 5) == range(3)
    assert trained_pairs("kitti2015", pretrained, 5) == range(0)
    assert len(build_test_set("kitti2015", tmp_path, pretrained)) == 5  # all of them
    held_out = build_test_set("kitti2015", tmp_path, finetuned)
    assert list(held_out.indices) == [3, 4]  # the model's own validation pairs
    assert torch.equal(held_out[0].disparity, build_dataset(finetuned, "val")[0].disparity)
    # tested together, the model that never saw KITTI gets the same pairs; the smaller holdout
    # of two fine-tuned models decides
    together = build_test_set("kitti2015", tmp_path, pretrained, trained_by=[pretrained, finetuned])
    assert list(together.indices) == [3, 4]
    other = tiny_config(*kitti, "data.holdout=1")
    assert list(build_test_set("kitti2015", tmp_path, finetuned,
                               trained_by=[finetuned, other]).indices) == [4]
    with pytest.raises(ConfigError, match="unknown dataset 'kitti2012'"):
        trained_pairs("kitti2012", pretrained, 5)
    with pytest.raises(DatasetError, match="trained on all 5 pairs of split 'training'"):
        build_test_set("kitti2015", tmp_path, tiny_config(*kitti))  # holdout 0


def test_the_test_scenes_depend_on_the_difficulty_level_not_its_spelling():
    # A text key keeps a number as written, so two checkpoints may spell one level two ways;
    # evaluating them together compares these settings.
    def settings(difficulty):
        cfg = load_config("cpu-small", overrides=[f"data.difficulty={difficulty}"])
        return settings_of_test_set("flying-shapes", cfg)["data.difficulty"]

    assert settings("0.50") == settings("0.5") == settings(".5") == 0.5
    assert settings("0.5") != settings("0.6")
    assert settings("easy") == "easy"
