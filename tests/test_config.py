import pytest
import yaml

from evland3d.config import ConfigError, dump_config, load_config


def test_defaults_are_paper_table_1():
    cfg = load_config()
    assert cfg.rate_hz == 10
    assert (cfg.likelihood.w_f, cfg.likelihood.w_s, cfg.likelihood.w_o) == (0.4, 0.2, 0.4)
    assert (cfg.belief.alpha, cfg.belief.b0, cfg.belief.tau, cfg.belief.temporal) == (0.95, 0.5, 0.75, True)
    assert (cfg.feasibility.rho_min_m, cfg.feasibility.enforce) == (0.55, True)
    assert (cfg.ibvs.gain, cfg.ibvs.v_xy_max_mps, cfg.ibvs.v_z_max_mps) == (0.8, 0.25, 0.30)


def test_shipped_default_yaml_equals_builtin_defaults():
    """Every key, with its default, in the file (scripts/write_default_config.py writes it), none missing."""
    import yaml

    from evland3d.config import Config, to_dict

    shipped = yaml.safe_load(open("configs/default.yaml"))
    assert shipped == to_dict(Config())
    assert to_dict(load_config("configs/default.yaml")) == to_dict(load_config())


def test_file_then_overrides_in_order(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("belief: {tau: 0.9}\nfeasibility: {rho_min_m: 0.7}\n")
    cfg = load_config(f, ["belief.tau=0.8", "belief.temporal=false", "feasibility.enforce=false"])
    assert cfg.belief.tau == 0.8 and cfg.belief.temporal is False
    assert cfg.feasibility.rho_min_m == 0.7 and cfg.feasibility.enforce is False


@pytest.mark.parametrize(
    "override, key",
    [
        ("belief.taux=0.8", "belief.taux"),
        ("nosuch=1", "nosuch"),
        ("belief.tau=high", "belief.tau"),
        ("belief.temporal=1", "belief.temporal"),
        ("grid.resolution_m=0", "grid.resolution_m"),
        ("belief.tau=1.5", "belief.tau"),
        ("search.pattern=lawnmower", "search.pattern"),
        ("search.speed_mps=0", "search.speed_mps"),
        ("search.speed_mps=50", "search.speed_mps"),
        ("sim.search.speed_mps=0.5", "sim.search.speed_mps"),  # the spiral's keys are under search now
    ],
)
def test_bad_override_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(overrides=[override])


def test_bad_file_key_names_file_and_key(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("likelihood: {w_x: 1}\n")
    with pytest.raises(ConfigError, match=r"c\.yaml.*likelihood\.w_x"):
        load_config(f)


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config(overrides=["belief.tau=0.8"])
    dump_config(cfg, tmp_path / "config.yaml")
    again = load_config(tmp_path / "config.yaml")
    assert again == cfg
    assert yaml.safe_load((tmp_path / "config.yaml").read_text())["belief"]["tau"] == 0.8


@pytest.mark.parametrize(
    "override, key",
    [
        ("baselines.px4_description.vote_share=0", "baselines.px4_description.vote_share"),
        ("baselines.px4_description.cell_m=-0.25", "baselines.px4_description.cell_m"),
        ("baselines.px4_slp.can_land_thr=1.5", "baselines.px4_slp.can_land_thr"),
        ("baselines.px4_slp.mean_diff_thr_m=0", "baselines.px4_slp.mean_diff_thr_m"),
        ("baselines.px4_slp.smoothing_land_cell=40", "baselines.px4_slp.smoothing_land_cell"),
        ("baselines.px4_slp.grid_size_m=1e5", "baselines.px4_slp.grid_size_m"),
        ("baselines.px4_slp.stride=abc", "baselines.px4_slp.stride"),
        ("baselines.elevation_map.max_variance_m2=1e-6", "baselines.elevation_map.max_variance_m2"),
        ("baselines.elevation_map.slope_critical_deg=90", "baselines.elevation_map.slope_critical_deg"),
        ("baselines.elevation_map.weights=[0, 0, 0]", "baselines.elevation_map.weights"),
        ("baselines.elevation_map.weights=[1, 1]", "baselines.elevation_map.weights"),
        ("baselines.elevation_map.footprint_radius_m=0.5", "baselines.elevation_map.footprint_radius_m"),
    ],
)
def test_bad_baseline_value_is_one_line_naming_the_key(override, key):
    """The baselines' parameters are range-checked config keys; the vehicle's footprint is not one of them."""
    with pytest.raises(ConfigError, match=key.replace(".", r"\.").replace("[", r"\[")) as exc:
        load_config(overrides=[override])
    assert "\n" not in str(exc.value)


def test_evaluate_refuses_a_bad_baseline_key_with_one_line(tmp_path, capsys):
    from evland3d.cli import main

    rc = main(["evaluate", "--quick", "--set", "baselines.px4_slp.can_land_thr=1.5", "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "baselines.px4_slp.can_land_thr" in err, err
    assert not (tmp_path / "ev" / "results.csv").exists()


def test_the_documented_simulated_image_size_is_the_camera_checks_bound():
    """default.yaml said [1, 8192] px while the camera check refused more than 4096: one bound, as documented."""
    import re
    from pathlib import Path

    from evland3d.errors import ConfigError
    from evland3d.geometry.camera import MAX_IMAGE_SIDE_PX

    text = (Path(__file__).resolve().parents[1] / "configs" / "default.yaml").read_text()
    for name in ("width", "height"):
        documented = re.search(rf"^    {name}: \d+  # \[1, (\d+)\] px", text, re.M)
        assert documented is not None and int(documented.group(1)) == MAX_IMAGE_SIDE_PX, name
    side = MAX_IMAGE_SIDE_PX
    fine = [f"sim.camera.fx={side / 2}", f"sim.camera.fy={side / 2}", f"sim.camera.cx={side / 2}"]
    load_config(overrides=[f"sim.camera.width={side}", *fine])
    with pytest.raises(ConfigError, match=rf"sim.camera.width.*\[1, {side}\]"):
        load_config(overrides=[f"sim.camera.width={side + 1}", *fine])


def test_a_section_whose_keys_are_all_commented_out_sets_nothing(tmp_path):
    """``belief:`` with every key below it commented out is YAML null: the section's defaults stay."""
    f = tmp_path / "c.yaml"
    f.write_text("belief:\n  # tau: 0.9\ngrid:\n  resolution_m: 0.2\n")
    cfg = load_config(f)
    assert cfg.belief == load_config(None).belief and cfg.grid.resolution_m == 0.2
    with pytest.raises(ConfigError, match="'belief' must be a mapping"):
        load_config(overrides=["belief=3"])
