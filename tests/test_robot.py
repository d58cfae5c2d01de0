"""sim.robot: built-ins, DH/MDH/URDF/TOML loaders, and bad input."""

import textwrap

import numpy as np
import pytest

from jointguard.sim.dynamics import Dynamics
from jointguard.sim.robot import (Inertial, RobotDescriptionError, builtin_robot_names, load_robot,
                                  robot_from_dh, robot_from_urdf)


def test_builtins_load():
    assert {"paper-2r", "ur5"} <= set(builtin_robot_names())
    paper = load_robot("paper-2r")
    assert paper.n_dof == 2
    assert [j.gear_ratio for j in paper.joints] == [100.0, 100.0]        # CSF-14-100, CSF-11-100
    assert paper.joints[0].torque_constant_nm_a == pytest.approx(0.0404)  # EC 45 flat 70 W
    assert paper.joints[1].link.mass_kg == pytest.approx(0.883)          # paper, link 2
    assert paper.joints[0].counts_per_joint_rev == 4 * 1024 * 100
    ur5 = load_robot("ur5")
    assert ur5.n_dof == 6
    # n·Tc·i_max matches the URDF effort limits (150 / 28 N·m) within 2 %.
    assert ur5.torque_limits() == pytest.approx([150, 150, 150, 28, 28, 28], rel=0.02)


def test_dh_and_modified_dh_describe_the_same_arm():
    inertial = [Inertial(1.0, np.array([-0.1, 0, 0]), np.diag([1e-3, 2e-3, 2e-3])),
                Inertial(0.5, np.array([-0.05, 0, 0]), np.diag([1e-4, 5e-4, 5e-4]))]
    standard = robot_from_dh("s", [dict(a=0.3, alpha=0.0, inertial=inertial[0]),
                                   dict(a=0.2, alpha=0.0, inertial=inertial[1])])
    # In modified DH the link lengths move to the next row; the link frames sit at the joints,
    # so the same bodies have their centres of mass 0.3 - 0.1 and 0.2 - 0.05 from the joint.
    modified = robot_from_dh("m", [dict(a=0.0, alpha=0.0, inertial=Inertial(1.0, np.array([0.2, 0, 0]), inertial[0].inertia_kgm2)),
                                   dict(a=0.3, alpha=0.0, inertial=Inertial(0.5, np.array([0.15, 0, 0]), inertial[1].inertia_kgm2))],
                             convention="modified")
    a, b = Dynamics(standard), Dynamics(modified)
    for q in ([0.1, 0.2], [1.0, -2.0]):
        assert a.mass_matrix(q) == pytest.approx(b.mass_matrix(q), rel=1e-12)
        assert a.gravity(q) == pytest.approx(b.gravity(q), rel=1e-12, abs=1e-12)


def test_toml_file(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(textwrap.dedent("""
        [robot]
        name = "one-link"
        kind = "dh"
        [[joint]]
        a = 0.5
        [joint.link]
        mass_kg = 2.0
        com_m = [-0.25, 0, 0]
        inertia_kgm2 = [0.001, 0.04, 0.04]
    """))
    robot = load_robot(str(path))
    assert robot.name == "one-link" and robot.n_dof == 1
    # Pendulum about z with g along -z of the base: no gravity torque; inertia m l² + I.
    assert Dynamics(robot).mass_matrix([0.0])[0, 0] == pytest.approx(2.0 * 0.25 ** 2 + 0.04 + robot.joints[0].reflected_inertia_kgm2)


URDF = """<robot name="bad">
  <link name="base"/>
  <link name="l1"><inertial><mass value="{mass}"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="{lower}" upper="{upper}" velocity="2" effort="10"/></joint>
</robot>"""


@pytest.mark.parametrize("text, message", [
    ("<robot><link", "cannot parse"),
    (URDF.format(mass="-1", lower="-1", upper="1"), "mass -1.0 kg is negative"),
    (URDF.format(mass="1", lower="1", upper="-1"), "position limits out of order"),
    (URDF.format(mass="nan", lower="-1", upper="1"), "expected finite numbers"),
    (URDF.format(mass="1", lower="-1", upper="1").replace('<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>', ""),
     "missing inertia"),
])
def test_broken_urdf_is_named(tmp_path, text, message):
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(RobotDescriptionError, match=message):
        robot_from_urdf(path)


def test_broken_toml_is_named(tmp_path):
    path = tmp_path / "nan.toml"
    path.write_text('[robot]\nname="x"\n[[joint]]\na = nan\n[joint.link]\nmass_kg = 1.0\ninertia_kgm2 = [1e-3, 1e-3, 1e-3]\n')
    with pytest.raises(RobotDescriptionError, match="finite"):
        load_robot(str(path))
    with pytest.raises(RobotDescriptionError, match="unknown robot 'nope'"):
        load_robot("nope")


def test_unphysical_inertia_rejected():
    with pytest.raises(RobotDescriptionError, match="triangle inequality"):
        Inertial(1.0, np.zeros(3), np.diag([1.0, 1.0, 3.0])).validated("link")


def test_readers_are_re_exported_from_sim_robot():
    import jointguard.sim.robot as robot_module
    from jointguard.sim import robot_dh, robot_toml, robot_urdf
    from jointguard.sim.robot import robot_from_toml
    assert robot_from_dh is robot_dh.robot_from_dh
    assert robot_from_urdf is robot_urdf.robot_from_urdf
    assert robot_from_toml is robot_toml.robot_from_toml
    assert {"robot_from_dh", "robot_from_urdf", "robot_from_toml"} <= set(dir(robot_module))
    with pytest.raises(AttributeError, match="no attribute 'robot_from_sdf'"):
        robot_module.robot_from_sdf


def test_observer_options_are_validated_and_summarised():
    from dataclasses import replace
    paper = load_robot("paper-2r")
    tuned = replace(paper, observer_options={"integration": "euler", "update_hz": 2000}).validated()
    assert tuned.observer_options == {"integration": "euler", "update_hz": 2000.0}
    summary = tuned.summary()["observer"]
    assert summary["integration"] == "euler" and summary["update_hz"] == 2000.0
    assert summary["gain_per_s"] == paper.observer_gain_per_s
    with pytest.raises(RobotDescriptionError, match="robot 'paper-2r': observer option word_width = 64; expected"):
        replace(paper, observer_options={"word_width": 64}).validated()
    with pytest.raises(RobotDescriptionError, match="'gain_per_s' is not an observer option; expected one of"):
        replace(paper, observer_options={"gain_per_s": 10.0}).validated()
