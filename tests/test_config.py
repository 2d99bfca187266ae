import pytest

from crossview.config import Config, dump_config, load_config, parse_config
from crossview.errors import InputError

from conftest import run_cli


def test_defaults_carry_the_seed_values():
    c = Config()
    r = c.registration
    assert (r.rotation_step_deg, r.group_size, r.radius_fraction, r.max_mean_error_m) == (3.0, 10, 0.1, 2.0)
    assert (r.theta_th_deg, r.t_th_m, r.p1_factor, r.h_fraction) == (10.0, 100.0, 2.0, 0.01)
    assert c.satellite.pairs.top_k == 5
    assert c.satellite.sgm.paths >= 8 and c.satellite.fusion.method == "adaptive"


def test_missing_file_and_empty_file_mean_defaults(tmp_path):
    assert load_config(tmp_path / "config.yaml") == Config()
    (tmp_path / "config.yaml").write_text("")
    assert load_config(tmp_path / "config.yaml") == Config()


def test_partial_config_keeps_other_defaults(tmp_path):
    p = tmp_path / "config.yaml"
    p.write_text("registration:\n  t_th_m: 50\nsatellite:\n  pairs:\n    top_k: 3\n")
    c = load_config(p)
    assert c.registration.t_th_m == 50 and c.registration.theta_th_deg == 10
    assert c.satellite.pairs.top_k == 3 and c.satellite.sgm.p1 == Config().satellite.sgm.p1
    assert load_config(p) == parse_config({"registration": {"t_th_m": 50}, "satellite": {"pairs": {"top_k": 3}}})
    assert "t_th_m: 50" in dump_config(c)


@pytest.mark.parametrize("text,needle", [
    ("registration:\n  theta_th: 3\n", "unknown key 'registration.theta_th'"),
    ("colour: red\n", "unknown key 'colour'"),
    ("registration:\n  theta_th_deg: ten\n", "key 'registration.theta_th_deg'"),
    ("registration:\n  rotation_step_deg: -3\n", "key 'registration.rotation_step_deg'"),
    ("satellite:\n  sgm:\n    paths: 5\n", "key 'satellite.sgm.paths'"),
    ("satellite:\n  pairs:\n    top_k: 0\n", "key 'satellite.pairs.top_k'"),
    ("- a\n- b\n", "top level must be a mapping"),
    ("a: [1, 2\n", "not valid YAML"),
])
def test_bad_config_is_one_line_naming_the_key(tmp_path, text, needle):
    p = tmp_path / "config.yaml"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        load_config(p)
    assert needle in str(e.value) and str(p) in str(e.value)
    assert "\n" not in str(e.value)


def test_cli_config_error_exit_2_no_traceback(tmp_path):
    (tmp_path / "config.yaml").write_text("registration:\n  theta_th_deg: '10 degrees'\n")
    r = run_cli("check", tmp_path, "--scheduler", "sync")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "registration.theta_th_deg" in lines[0] and "config.yaml" in lines[0]
    assert "Traceback" not in r.stderr


def test_section_hash_tracks_only_its_section():
    a, b = Config(), parse_config({"mesh": {"sigma_m": 0.5}})
    assert a.section_hash("mesh") != b.section_hash("mesh")
    assert a.section_hash("satellite") == b.section_hash("satellite")
