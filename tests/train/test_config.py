import pytest

from adaptlps.shared.errors import ConfigError
from adaptlps.train.config import GPU_MODEL, ModelConfig, TrainConfig, apply_overrides


def test_defaults_hold_the_fields_the_adaptation_code_reads():
    cfg = TrainConfig()
    assert cfg.method == "source-only" and cfg.imn and cfg.ms_fsot and cfg.ias
    # one batch-norm regime: target batches meet the source statistics, nothing recalibrated
    assert cfg.target_bn == "source" and not cfg.pdc_lite and not cfg.calibrates
    assert cfg.ot_scales == (4, 8, 16, 32) and cfg.ot_scale_weights == (1.0, 1.0, 1.0, 1.0)
    assert (cfg.ot_weight, cfg.ot_reg, cfg.ot_reg_m, cfg.ias_samples) == (0.1, 0.1, 1.0, 64)
    assert (cfg.gca_weight, cfg.entropy_weight, cfg.udabp_weight) == (1.0, 0.1, 1.0)
    assert cfg.udabp_lr_scale == 10.0
    assert cfg.udabp_warmup and cfg.ias_curriculum and cfg.pose_corrected and not cfg.semantic_only
    assert cfg.label_space == "challenge16" and cfg.crop_width == 768 and cfg.patience == 5
    assert cfg.base_lr == 0.07 and TrainConfig(optimizer="adam").base_lr == 1e-4
    assert cfg.selection == ("source_val", "PQ")
    assert TrainConfig(method="oracle").selection == ("target_val", "PQ")


def test_toml_file_with_model_table_and_overrides(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text(
        'method = "adaptlps"\nepochs = 3\not_scales = [8, 16]\not_scale_weights = [1, 2]\n'
        '[model]\npreset = "gpu"\ndepth = 1\n'
    )
    cfg = TrainConfig.load(path, ["lr=0.01", "imn=false", "out_dir=runs/x", "model.width=24"])
    assert cfg.method == "adaptlps" and cfg.epochs == 3 and cfg.ot_scales == (8, 16)
    assert cfg.ot_scale_weights == (1.0, 2.0)  # ints widen to floats
    assert cfg.model == ModelConfig(**{**GPU_MODEL.__dict__, "depth": 1, "width": 24})
    assert cfg.lr == 0.01 and cfg.imn is False and cfg.out_dir == "runs/x"
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert apply_overrides(cfg, ["ot_scales=4,32", "lr=none"]).ot_scales == (4, 32)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("nope=1", "unknown key"),
        ("model.nope=1", "unknown key"),
        ("batch_size=2.5", "must be an integer"),
        ("imn=maybe", "true or false"),
        ("method=magic", "method must be one of"),
        ("ot_scales=[4, 64]", "subset"),
        ("ot_scales=[4, 8]", "one weight per entry"),
        ("select_metric=target_val/PQ", "leaks"),
        ("select_metric=source_val/XQ", "select_metric must be"),
        ("noequals", "key=value"),
        ("nms_kernel=4", "odd"),
        ("center_merge_m=-1.0", "center_merge_m must be >= 0"),
        ("center_sigma_scale=-0.1", "center_sigma_scale must be >= 0"),
    ],
)
def test_bad_overrides_are_config_errors(override, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig.load(None, [override])


def test_a_run_that_selects_on_the_target_evaluates_it():
    with pytest.raises(ConfigError, match="val_target = false leaves out"):
        TrainConfig.load(None, ["method=oracle", "val_target=false"])
    assert TrainConfig.load(None, ["val_target=false"]).selection == ("source_val", "PQ")


def test_the_source_regime_is_not_recalibrated():
    with pytest.raises(ConfigError, match="set pdc_lite = false"):
        TrainConfig.load(None, ["method=adaptlps", "pdc_lite=true"])
    assert TrainConfig.load(None, ["method=adaptlps", "pdc_lite=true", "target_bn=domain"])
    assert TrainConfig.load(None, ["method=source-only", "pdc_lite=true"])  # not calibrated


def test_target_selection_when_asked():
    cfg = TrainConfig.load(None, ["select_on_target_labels=true", "select_metric=target_val/mIoU"])
    assert cfg.selection == ("target_val", "mIoU")


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        TrainConfig.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("epochs = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        TrainConfig.load(bad)
    bad.write_text('model = "huge"')
    with pytest.raises(ConfigError, match="unknown model preset"):
        TrainConfig.load(bad)


def test_imn_trained_end_to_end_needs_the_target_backward():
    with pytest.raises(ConfigError, match="target backward"):
        TrainConfig(method="adaptlps", imn_weight=0.0, target_backward=False)
    TrainConfig(method="adaptlps", imn_weight=1.0, target_backward=False)
    TrainConfig(method="gca", imn=False, imn_weight=0.0, target_backward=False)


def test_knn_settings_are_checked():
    for bad in ({"knn": -1}, {"knn_window": 4}, {"knn_window": 0}, {"knn_cutoff_m": 0.0}):
        with pytest.raises(ConfigError, match="knn"):
            TrainConfig(**bad)
    assert TrainConfig(knn=0).knn == 0  # off
