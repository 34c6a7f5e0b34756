"""The airframe file: Table 1 defaults, sourced extras, and refusal of bad values."""

import pytest

from vehicle.airframe import DEFAULT_AIRFRAME_PATH, AirframeError, load_airframe


def test_default_airframe_is_table1():
    af = load_airframe()
    assert (af.arm_length_m, af.mass_kg) == (0.3, 0.6)
    assert (af.inertia_x_kgm2, af.inertia_y_kgm2, af.inertia_z_kgm2) == (0.0154, 0.0150, 0.0309)


def test_hover_needs_40_to_60_percent_of_max_thrust():
    assert 0.40 <= load_airframe().hover_thrust_fraction <= 0.60


def _write(tmp_path, transform):
    text = transform(DEFAULT_AIRFRAME_PATH.read_text())
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("transform, words", [
    (lambda t: t.replace("mass_kg = 0.6 ", ""), "missing parameter frame.mass_kg"),
    (lambda t: t.replace("mass_kg = 0.6 ", "mass_kg = -0.6 "), "frame.mass_kg must be positive"),
    (lambda t: t.replace("mass_kg = 0.6 ", 'mass_kg = "heavy" '), "frame.mass_kg must be a number"),
    (lambda t: t.replace("resistance_ohm = 0.1 ", "resistance_ohm = nan "), "motor.resistance_ohm must be finite"),
    (lambda t: t.replace("k_thrust_n_per_radps2 = 5.82e-6", "k_thrust_n_per_radps2 = 5.82e-8"), "cannot lift"),
    (lambda t: t.replace("[battery]", "[battery]\nvolts = 3"), "unknown parameter(s) battery.volts"),
    (lambda t: t.replace("mass_kg = 0.6 ", "mass_kg = = 0.6 "), "not valid TOML"),
])
def test_bad_airframe_is_refused_naming_file_and_parameter(tmp_path, transform, words):
    p = _write(tmp_path, transform)
    with pytest.raises(AirframeError) as exc:
        load_airframe(p)
    assert str(p) in str(exc.value)
    assert words in str(exc.value)


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(AirframeError, match="cannot read airframe file"):
        load_airframe(tmp_path / "nope.toml")


def test_the_vehicle_never_starts_with_a_bad_airframe(tmp_path):
    import subprocess
    import sys

    p = _write(tmp_path, lambda t: t.replace("inertia_z_kgm2 = 0.0309", "inertia_z_kgm2 = -1"))
    res = subprocess.run([sys.executable, "-m", "gcs_bridge.cli", "run", "--airframe", str(p), "--no-zenoh",
                          "--instance", "97", "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "frame.inertia_z_kgm2 must be positive" in res.stderr and str(p) in res.stderr
    assert "mavquad ready" not in res.stdout
