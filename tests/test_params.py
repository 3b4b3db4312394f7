"""Airframe files: Table 2 values, presets, and clear errors for bad files."""

from __future__ import annotations

import pytest

from sitl.params import AirframeError, load_airframe


def test_f450_has_table_2_values():
    fr = load_airframe("f450")
    assert fr.body.mass_kg == 0.812
    assert fr.body.arm_length_m == 0.22
    assert fr.body.inertia_kgm2 == (0.01085, 0.01092, 0.02121)
    assert fr.body.rotor_inertia_kgm2 == 5.225e-5
    assert fr.rotors.thrust_coefficient == 1.1236e-5
    assert fr.rotors.moment_coefficient == 1.4088e-7
    assert (fr.rotors.speed_min_rad_s, fr.rotors.speed_max_rad_s) == (0.0, 1425.0)
    c = fr.cascade
    assert (c.attitude.kp, c.attitude.kd, c.altitude.kp, c.altitude.kd) == (10, 6, 10, 6)
    assert (c.position.kp, c.position.kd) == (2, 3)


def test_paper_preset_extends_f450_with_the_printed_forms():
    paper = load_airframe("f450-paper")
    assert paper.body == load_airframe("f450").body
    assert paper.cascade.torque_form == "paper" and not paper.cascade.rate_feedforward
    assert paper.rotors.time_constant_s == pytest.approx(1 / 0.5721)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('extends = "f450"\n[body]\nmas_kg = 1.0\n', "unknown key 'body.mas_kg'"),
        ('extends = "f450"\n[cascade.position]\nkp = "fast"\n', "'cascade.position.kp' must be"),
        ('extends = "f450"\ncolour = "red"\n', "unknown key 'colour'"),
        ('extends = "f450"\n[cascade]\ntorque_form = "magic"\n', "torque_form must be"),
        ('extends = "nope"\n', "airframe 'nope' not found"),
        ("name = [\n", "bad.toml: Invalid value"),
    ],
)
def test_bad_airframe_file_names_the_problem(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(AirframeError) as err:
        load_airframe(str(path))
    assert message in str(err.value)
    assert "\n" not in str(err.value).strip()
