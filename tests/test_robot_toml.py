"""sim.robot_toml: the [observer] table's options and the order of the 6-value inertia form."""

import textwrap

import numpy as np
import pytest

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.observer_config import (DEFAULTS, FRICTION_COMPENSATIONS, FRICTION_KINDS, INTEGRATIONS,
                                            REST_FRICTIONS, ObserverConfig)
from jointguard.sim.robot import RobotDescriptionError, load_robot
from jointguard.sim.robot_toml import robot_from_toml

ONE_LINK = """
[robot]
name = "one-link"
kind = "dh"
[[joint]]
a = 0.5
alpha = 0.7
[joint.link]
mass_kg = 2.0
com_m = [-0.25, 0.02, 0.01]
{link}
{observer}
"""


def _write(tmp_path, link="inertia_kgm2 = [0.001, 0.04, 0.04]", observer="", name="arm.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(ONE_LINK.format(link=link, observer=observer)))
    return path


# ----------------------------------------------------------------------------- [observer]

# For each option, a value other than its default, so that reaching the config proves the read.
OPTIONS = {
    "friction_kind": next(k for k in FRICTION_KINDS if k != DEFAULTS["friction_kind"]),
    "rest_friction": next(k for k in REST_FRICTIONS if k != DEFAULTS["rest_friction"]),
    "integration": next(k for k in INTEGRATIONS if k != DEFAULTS["integration"]),
    "friction_compensation": next(k for k in FRICTION_COMPENSATIONS if k != DEFAULTS["friction_compensation"]),
    "update_hz": 2500.0,
    "word_width": 40,
}


def _toml_value(value):
    return f'"{value}"' if isinstance(value, str) else repr(value).lower()


@pytest.mark.parametrize("key", sorted(OPTIONS))
def test_each_observer_option_is_read_and_reaches_the_observer_config(tmp_path, key):
    value = OPTIONS[key]
    robot = robot_from_toml(_write(tmp_path, observer=f"[observer]\n{key} = {_toml_value(value)}"))
    assert robot.observer_options == {key: value}
    assert robot.summary()["observer"][key] == value
    config = ObserverConfig.for_robot(robot)
    assert getattr(config, key) == value
    # The others keep their defaults.
    for other in set(OPTIONS) - {key}:
        assert getattr(config, other) == DEFAULTS[other]


def test_all_options_together_with_the_existing_keys(tmp_path):
    lines = "\n".join(f"{k} = {_toml_value(v)}" for k, v in OPTIONS.items())
    observer = f"[observer]\ngain_per_s = 25.0\ncontact_threshold_nm = [0.3]\ncollision_threshold_nm = [0.5]\n" \
               f"calibration = \"seeds 1, 2\"\n{lines}"
    robot = robot_from_toml(_write(tmp_path, observer=observer))
    assert robot.observer_options == OPTIONS
    assert robot.observer_gain_per_s == 25.0
    assert robot.contact_threshold_nm == (0.3,) and robot.collision_threshold_nm == (0.5,)
    config = ObserverConfig.for_robot(robot, integration="euler" if OPTIONS["integration"] != "euler" else "exact")
    assert config.gain_per_s == (25.0,) and config.collision_threshold_nm == (0.5,)
    assert config.integration != OPTIONS["integration"]          # an override still wins
    assert config.update_hz == 2500.0 and config.word_width == 40


def test_update_hz_given_as_an_integer_is_a_float(tmp_path):
    robot = robot_from_toml(_write(tmp_path, observer="[observer]\nupdate_hz = 500"))
    assert robot.observer_options == {"update_hz": 500.0}
    assert isinstance(robot.observer_options["update_hz"], float)


def test_no_observer_table_means_no_options(tmp_path):
    robot = robot_from_toml(_write(tmp_path))
    assert robot.observer_options == {}
    assert load_robot("paper-2r").observer_options == {}


@pytest.mark.parametrize("line, message", [
    ('friction_kind = "lugre"', "friction_kind = 'lugre'; expected one of " + ", ".join(FRICTION_KINDS)),
    ('rest_friction = "stick"', "rest_friction = 'stick'; expected one of " + ", ".join(REST_FRICTIONS)),
    ('integration = "rk4"', "integration = 'rk4'; expected one of " + ", ".join(INTEGRATIONS)),
    ('friction_compensation = "both"',
     "friction_compensation = 'both'; expected one of " + ", ".join(FRICTION_COMPENSATIONS)),
    ("integration = 1", "integration = 1; expected one of"),
    ("update_hz = 0", "update_hz = 0; expected a rate > 0 Hz"),
    ("update_hz = -1000.0", r"update_hz = -1000.0; expected a rate > 0 Hz"),
    ("update_hz = inf", "update_hz = inf; expected a rate > 0 Hz"),
    ('update_hz = "1000"', "update_hz = '1000'; expected a rate > 0 Hz"),
    ("update_hz = true", "update_hz = True; expected a rate > 0 Hz"),
    ("word_width = 31", r"word_width = 31; expected an integer 32\.\.48"),
    ("word_width = 49", r"word_width = 49; expected an integer 32\.\.48"),
    ("word_width = 36.0", r"word_width = 36.0; expected an integer 32\.\.48"),
    ("word_width = true", r"word_width = True; expected an integer 32\.\.48"),
    ("gain = 10.0", r"\[observer\] has unknown keys \['gain'\]; expected some of gain_per_s, "),
])
def test_bad_observer_option_names_file_key_value_and_choices(tmp_path, line, message):
    path = _write(tmp_path, observer=f"[observer]\n{line}", name="bad-observer.toml")
    with pytest.raises(RobotDescriptionError, match=message) as info:
        robot_from_toml(path)
    assert f"robot file '{path}': [observer]" in str(info.value)
    assert "\n" not in str(info.value)


def test_observer_options_of_a_urdf_robot_file(tmp_path):
    urdf = tmp_path / "one.urdf"
    urdf.write_text("""<robot name="one"><link name="base"/>
      <link name="l1"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
      </inertial></link>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" velocity="2" effort="10"/></joint></robot>""")
    path = tmp_path / "one.toml"
    path.write_text('[robot]\nkind = "urdf"\nfile = "one.urdf"\n[[joint]]\ngear_ratio = 50.0\n'
                    '[observer]\nword_width = 44\nintegration = "euler"\n')
    robot = robot_from_toml(path)
    assert robot.observer_options == {"word_width": 44, "integration": "euler"}
    path.write_text(path.read_text().replace("word_width = 44", "word_width = 60"))
    with pytest.raises(RobotDescriptionError, match=f"robot file '{path}': \\[observer\\] word_width = 60"):
        robot_from_toml(path)


# ----------------------------------------------------------------------------- inertia order

# A link whose tensor has three distinct products of inertia (kg·m²), about its centre of mass.
XX, YY, ZZ, XY, XZ, YZ = 0.050, 0.040, 0.030, -0.002, 0.003, -0.001
TENSOR = np.array([[XX, XY, XZ], [XY, YY, YZ], [XZ, YZ, ZZ]])
PRINCIPAL_FIRST = [XX, YY, ZZ, XY, XZ, YZ]
URDF_ORDER = [XX, XY, XZ, YY, YZ, ZZ]


@pytest.mark.parametrize("link", [
    f"inertia_kgm2 = {PRINCIPAL_FIRST}",
    f'inertia_kgm2 = {PRINCIPAL_FIRST}\ninertia_order = "xx_yy_zz_xy_xz_yz"',
    f'inertia_kgm2 = {URDF_ORDER}\ninertia_order = "xx_xy_xz_yy_yz_zz"',
    f"inertia_kgm2 = {TENSOR.tolist()}",
])
def test_the_same_link_in_either_order_loads_to_the_same_inertia(tmp_path, link):
    robot = robot_from_toml(_write(tmp_path, link=link))
    reference = robot_from_toml(_write(tmp_path, link=f"inertia_kgm2 = {TENSOR.tolist()}", name="ref.toml"))
    assert robot.joints[0].link.inertia_kgm2 == pytest.approx(reference.joints[0].link.inertia_kgm2, abs=1e-15)
    # The DH link frame is turned by alpha = 0.7 about x against the joint frame: the products
    # matter, so equal tensors give equal mass matrices.
    for q in ([0.0], [1.1]):
        assert Dynamics(robot).mass_matrix(q) == pytest.approx(Dynamics(reference).mass_matrix(q), rel=1e-12)


@pytest.mark.parametrize("values, order, assumed, other", [
    (URDF_ORDER, None, "xx, yy, zz, xy, xz, yz", "xx_xy_xz_yy_yz_zz"),
    (PRINCIPAL_FIRST, "xx_xy_xz_yy_yz_zz", "xx, xy, xz, yy, yz, zz", "xx_yy_zz_xy_xz_yz"),
])
def test_the_wrong_order_says_which_was_assumed_and_names_the_key(tmp_path, values, order, assumed, other):
    link = f"inertia_kgm2 = {values}" + (f'\ninertia_order = "{order}"' if order else "")
    with pytest.raises(RobotDescriptionError, match="negative principal moment") as info:
        robot_from_toml(_write(tmp_path, link=link))
    text = str(info.value)
    assert f"read as [{assumed}]" in text
    assert f'set inertia_order = "{other}"' in text
    assert "joint 1 link" in text and "\n" not in text


def test_bad_inertia_order_is_refused(tmp_path):
    with pytest.raises(RobotDescriptionError,
                       match="inertia_order = 'xx_xy_xz'; expected one of xx_yy_zz_xy_xz_yz, xx_xy_xz_yy_yz_zz"):
        robot_from_toml(_write(tmp_path, link=f'inertia_kgm2 = {URDF_ORDER}\ninertia_order = "xx_xy_xz"'))
    with pytest.raises(RobotDescriptionError, match="inertia_order applies to the 6-value form only"):
        robot_from_toml(_write(tmp_path, link='inertia_kgm2 = [0.01, 0.02, 0.02]\ninertia_order = "xx_xy_xz_yy_yz_zz"'))


def test_principal_and_tensor_forms_carry_no_order_hint(tmp_path):
    with pytest.raises(RobotDescriptionError, match="negative principal moment") as info:
        robot_from_toml(_write(tmp_path, link="inertia_kgm2 = [-0.01, 0.02, 0.02]"))
    assert "inertia_order" not in str(info.value)
