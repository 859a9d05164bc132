"""Profiles: the shipped ones validate; every class of bad field gives one line naming the field."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from mrm_hil.config import load_profile, shipped_profiles
from mrm_hil.errors import ConfigError
from mrm_hil.emulator.build import true_drives

SHIPPED = Path(__file__).resolve().parents[1] / "profiles"


def test_shipped_profiles_load_by_name():
    assert {"mrm2", "mrm3"} <= set(shipped_profiles())
    p2, p3 = load_profile("mrm2"), load_profile("mrm3")
    assert (p2.n_joints, p3.n_joints) == (2, 3)
    assert p2.arm.plane.value == "vertical"
    assert all(j.motor_encoder_counts_per_rev == 16384 for j in p2.joints)
    assert p2.emulator.hysteresis_nm == pytest.approx(0.3)
    assert load_profile(SHIPPED / "mrm2.toml").hash == p2.hash


def _bad_profile(tmp_path: Path, edit) -> Path:
    text = (SHIPPED / "mrm2.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(edit(text))
    return path


@pytest.mark.parametrize(
    "edit, must_name",
    [
        (lambda s: s.replace("gear_ratio = 100.0", "gear_ratio = 100.0\ngear_ratoi = 3", 1), "joints.0.gear_ratoi: unknown key"),
        (lambda s: s.replace("link_length_m = [0.30, 0.30]\n", ""), "arm.link_length_m: missing field"),
        (lambda s: s.replace("rate_hz = 1000.0", 'rate_hz = "fast"'), "control.rate_hz"),
        (lambda s: s.replace("gear_ratio = 100.0", "gear_ratio = 0.5", 1), "joints.0.gear_ratio"),
        (lambda s: s.replace("hysteresis_nm = 0.3", "hysteresis_nm = nan"), "emulator.hysteresis_nm"),
        (lambda s: s.replace("k_f0_nm_per_rad = 1.9e4", "k_f0_nm_per_rad = inf", 1), "k_f0_nm_per_rad"),
        (lambda s: s.replace("node_id = 2", "node_id = 1"), "node_id values must be unique"),
        (lambda s: s.replace("[bus]", "[bus\n"), "not valid TOML"),
    ],
    ids=["unknown-key", "missing", "wrong-type", "out-of-range", "nan", "inf", "cross-field", "syntax"],
)
def test_bad_profile_gives_one_line_naming_the_field(tmp_path, edit, must_name):
    path = _bad_profile(tmp_path, edit)
    with pytest.raises(ConfigError) as info:
        load_profile(path)
    message = str(info.value)
    assert must_name in message
    assert "\n" not in message
    assert info.value.exit_code == 2


def test_unknown_profile_name_lists_shipped_ones():
    with pytest.raises(ConfigError, match="shipped: .*mrm2"):
        load_profile("nonexistent-profile")


def test_profile_is_frozen_and_hash_tracks_content(tmp_path):
    p = load_profile("mrm2")
    with pytest.raises(Exception):
        p.name = "x"
    other = p.with_overrides(human={"amplitude_m": 0.03})
    assert other.hash != p.hash
    assert other.plant_hash == p.plant_hash  # the human does not invalidate a calibration
    stiffer = p.with_overrides(emulator={"seed": 8})
    assert stiffer.plant_hash != p.plant_hash


def test_true_drive_deviates_from_nominal_by_the_profile_seed():
    p = load_profile("mrm2")
    a, b = true_drives(p), true_drives(p)
    assert a == b
    nominal = p.joints[0].drive.k_f0_nm_per_rad
    assert a[0].k_f0_nm_per_rad != nominal
    assert abs(a[0].k_f0_nm_per_rad / nominal - 1) <= p.emulator.drive_deviation_rel
    assert true_drives(p.with_overrides(emulator={"seed": 99}))[0] != a[0]


# ------------------------------------------------------------------------------------ extends


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _message(path) -> str:
    with pytest.raises(ConfigError) as info:
        load_profile(path)
    message = str(info.value)
    assert "\n" not in message and info.value.exit_code == 2
    return message


def test_mrm2_vm_is_mrm2_with_its_differences():
    """mrm2-vm.toml says only how it differs; resolved, it is mrm2 with exactly those values (the
    same profile as the full file it replaced: same hash, mrm2's plant hash)."""
    vm, mrm2 = load_profile("mrm2-vm"), load_profile("mrm2")
    assert vm.extends == "mrm2"
    expected = mrm2.model_dump(mode="json")
    expected["name"], expected["description"] = "mrm2-vm", vm.description
    expected["control"]["spin_window_s"] = 0.005
    for joint in expected["joints"]:
        joint.update(command_timeout_s=1.0, heartbeat_timeout_s=1.0)
    expected["safety"].update(feedback_loss_limit=500, overrun_limit=100, discovery_timeout_s=2.0, ack_timeout_s=0.5,
                              torque_mismatch_limit_nm=40.0, torque_mismatch_cycles=50)
    assert vm.model_dump(mode="json") == expected
    assert vm.plant_hash == mrm2.plant_hash
    assert "extends" not in vm.model_dump()  # not part of either hash


def test_an_extending_profile_hashes_as_the_same_values_written_out(tmp_path):
    vm = load_profile("mrm2-vm")
    full = _write(tmp_path / "full.json", json.dumps(vm.model_dump(mode="json")))
    assert (load_profile(full).hash, load_profile(full).plant_hash) == (vm.hash, vm.plant_hash)


def test_joints_are_overridden_by_name_in_the_parents_order(tmp_path):
    child = _write(tmp_path / "child.toml", """
extends = "mrm2"
name = "child"
[[joints]]
name = "elbow"
torque_limit_nm = 0.3
friction = { coulomb_nm = 0.03 }
[[joints]]
name = "shoulder"
speed_limit_rad_s = 2.0
""")
    parent, prof = load_profile("mrm2"), load_profile(child)
    assert [j.name for j in prof.joints] == ["shoulder", "elbow"]
    shoulder, elbow = prof.joints
    assert shoulder == parent.joints[0].model_copy(update={"speed_limit_rad_s": 2.0})
    assert elbow.torque_limit_nm == 0.3 and elbow.link_encoder_zero_count == parent.joints[1].link_encoder_zero_count
    # nested tables merge key by key: the other friction values are the parent's
    assert elbow.friction == parent.joints[1].friction.model_copy(update={"coulomb_nm": 0.03})
    # name and description are the child's, not inherited
    assert (prof.name, prof.description) == ("child", "")


def test_tables_merge_and_arrays_replace(tmp_path):
    child = _write(tmp_path / "c.toml", """
extends = "mrm2"
name = "c"
[arm]
start_pose_rad = [-1.4, 1.4]
[emulator]
faults = ["drop-feedback:at=2,joint=1"]
[emulator.force_sensor]
noise_n = 0.0
""")
    parent, prof = load_profile("mrm2"), load_profile(child)
    assert prof.arm.start_pose_rad == (-1.4, 1.4)
    assert prof.arm.link_length_m == parent.arm.link_length_m
    assert prof.emulator.faults == ("drop-feedback:at=2,joint=1",)
    assert prof.emulator.force_sensor == parent.emulator.force_sensor.model_copy(update={"noise_n": 0.0})
    assert prof.safety == parent.safety and prof.bus == parent.bus


def test_extends_chains_through_relative_paths(tmp_path):
    # base.toml is raw data, not a whole profile (no arm, no joints of its own)
    _write(tmp_path / "base.toml", 'extends = "mrm2"\nname = "base"\n[safety]\noverrun_limit = 20\n')
    child = _write(tmp_path / "sub" / "child.toml", 'extends = "../base.toml"\nname = "child"\n[human]\npresent = false\n')
    prof = load_profile(child)
    assert prof.safety.overrun_limit == 20 and prof.human.present is False
    assert prof.joints == load_profile("mrm2").joints


@pytest.mark.parametrize("table, must_name", [
    ('[[joints]]\nname = "wrist"\ngear_ratio = 50.0\n', ("joints.0.name: 'wrist' is not a joint of mrm2", "shoulder, elbow")),
    ('[[joints]]\ngear_ratio = 50.0\n', ("joints.0.name", "names the joint of mrm2")),
    ('[[joints]]\nname = "elbow"\n[[joints]]\nname = "elbow"\n', ("joints.1.name", "overridden twice")),
    ('joints = 3\n', ("joints: must be an array",)),
])
def test_bad_joint_overrides_are_one_line(tmp_path, table, must_name):
    child = _write(tmp_path / "child.toml", f'extends = "mrm2"\nname = "child"\n{table}')
    message = _message(child)
    assert message.startswith(f"profile {child}: ")
    for text in must_name:
        assert text in message, message


def test_extends_cycles_and_missing_parents_are_one_line_naming_the_files(tmp_path):
    a = _write(tmp_path / "a.toml", 'extends = "b.toml"\nname = "a"\n')
    b = _write(tmp_path / "b.toml", 'extends = "a.toml"\nname = "b"\n')
    assert _message(a) == f"profile {a}: extends makes a cycle: {a} -> {b} -> {a}"
    own = _write(tmp_path / "own.toml", 'extends = "own.toml"\nname = "own"\n')
    assert "extends makes a cycle" in _message(own)
    lost = _write(tmp_path / "lost.toml", 'extends = "nowhere.toml"\nname = "lost"\n')
    assert _message(lost) == f"profile {lost}: extends 'nowhere.toml': no such file {tmp_path / 'nowhere.toml'}"
    assert "not a shipped profile (shipped: mrm2" in _message(_write(tmp_path / "x.toml", 'extends = "mrm9"\nname = "x"\n'))
    assert "extends: must be" in _message(_write(tmp_path / "y.toml", 'extends = 2\nname = "y"\n'))
    # an error in the parent names the parent
    _write(tmp_path / "broken.toml", "[bus\n")
    message = _message(_write(tmp_path / "z.toml", 'extends = "broken.toml"\nname = "z"\n'))
    assert message.startswith(f"profile {tmp_path / 'broken.toml'}: not valid TOML")


def test_a_child_must_name_itself(tmp_path):
    assert "name: missing field" in _message(_write(tmp_path / "anon.toml", 'extends = "mrm2"\n'))


# -------------------------------------------------------------------- protocol and node ids


def test_an_unknown_protocol_is_a_profile_error(tmp_path):
    path = _bad_profile(tmp_path, lambda s: s.replace('protocol = "mrmcan"', 'protocol = "canopen"'))
    message = _message(path)
    assert "bus.protocol: unknown protocol 'canopen'; installed protocols: cia402, mit, mrmcan" in message


def test_node_ids_span_the_protocol_range():
    from mrm_hil.config import NODE_ID_MAX, NODE_ID_MIN
    from mrm_hil.drivers.mrmcan import codec

    assert (NODE_ID_MIN, NODE_ID_MAX) == (codec.MIN_NODE, codec.MAX_NODE) == (1, 127)
    p = load_profile("mrm2")
    joints = [j.model_dump() for j in p.joints]
    joints[0]["node_id"], joints[1]["node_id"] = 1, 127
    assert p.with_overrides(joints=joints, force_sensor={"present": False}).joints[1].node_id == 127
    for bad in (0, 128):
        joints[1]["node_id"] = bad
        with pytest.raises(ConfigError, match="joints.1.node_id"):
            p.with_overrides(joints=joints)
    for bad in (0, 128):
        with pytest.raises(ConfigError, match="force_sensor.node_id"):
            p.with_overrides(force_sensor={"node_id": bad})


@pytest.mark.parametrize("nodes, sensor", [([1, 40], True), ([1, 40], False), ([5, 31], True), ([126, 127], False)])
def test_what_the_protocol_schedule_refuses_is_a_profile_error(nodes, sensor):
    """The bus-load check of `run` asks the protocol for the cycle's frames: node ids it refuses
    there are refused when the profile is loaded (exit 2), not when the session starts."""
    from mrm_hil.drivers.mrmcan import PROTOCOL
    from mrm_hil.errors import ProtocolError

    p = load_profile("mrm2")
    joints = [dict(j.model_dump(), node_id=n) for j, n in zip(p.joints, nodes)]
    try:
        PROTOCOL.cycle_frames(2, sensor, nodes)
    except ProtocolError as e:
        with pytest.raises(ConfigError) as info:
            p.with_overrides(joints=joints, force_sensor={"present": sensor})
        assert f"joints: protocol mrmcan refuses node ids {nodes}: {e}" in str(info.value)
    else:
        p.with_overrides(joints=joints, force_sensor={"present": sensor})


def test_no_frame_of_a_joint_shares_an_id_with_the_force_sensor():
    """Why a joint and the sensor may have the same node number: a joint's frames (TORQUE_CMD of
    its group, FEEDBACK, CONTROL, CONTROL_ACK, STATUS) and the sensor's (FT_FEEDBACK) lie in
    disjoint id ranges for every pair of node ids."""
    from mrm_hil.drivers.mrmcan import codec

    nodes = range(codec.MIN_NODE, codec.MAX_NODE + 1)
    joint_ids = set()
    for n in nodes:
        joint_ids |= {codec.TORQUE_CMD_BASE_ID + codec.command_slot(n)[0], codec.FEEDBACK_BASE_ID + n,
                      codec.CONTROL_BASE_ID + n, codec.CONTROL_ACK_BASE_ID + n, codec.STATUS_BASE_ID + n}
    sensor_ids = {codec.encode_ft_feedback(n, 0.0, 0.0, 0.0, 0, 0).arbitration_id for n in nodes}
    assert not joint_ids & sensor_ids
    assert codec.HOST_HEARTBEAT_ID not in joint_ids | sensor_ids
    assert all(codec.is_mrmcan_id(i) for i in joint_ids | sensor_ids)


def test_a_session_runs_with_the_sensor_on_a_joints_node_number(tmp_path, channel):
    from mrm_hil.host.session import Session, SessionOptions

    p = load_profile("mrm2").with_overrides(bus={"channel": channel}, force_sensor={"node_id": 2})
    result = Session(p, SessionOptions(controller="pd", duration_s=0.2, lockstep=True, log_path=tmp_path / "s.mcap",
                                       seed=1)).run()
    assert result.exit_code == 0, result.reason
    assert result.stats["feedback_lost"] == [0, 0] and result.stats["frames_rejected"] == [0, 0]


# ---------------------------------------------------------------- profile check: what run resolves


def _cli(*args: str):
    import io
    import sys
    from contextlib import redirect_stderr, redirect_stdout
    from unittest import mock

    from mrm_hil.cli import main

    out, err = io.StringIO(), io.StringIO()
    with mock.patch.object(sys, "argv", ["mrm-hil", *map(str, args)]), redirect_stdout(out), redirect_stderr(err):
        try:
            main()
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 0
    return code, out.getvalue(), err.getvalue()


def _check_output(stdout: str) -> tuple[dict, list[str]]:
    end = stdout.index("\n}\n") + 3
    return json.loads(stdout[:end]), stdout[end:].splitlines()


def test_profile_check_prints_every_controllers_gains_in_use(tmp_path):
    from mrm_hil.control.gains import controller_gains, gains_table

    path = _write(tmp_path / "g.toml", 'extends = "mrm2"\nname = "g"\n[controllers.pd]\nstiffness_nm_per_rad = 150.0\n'
                  '[controllers.proposed]\nkp_per_s = 20.0\ninertial_feedforward = 0\n')
    code, out, err = _cli("profile", "check", path)
    assert code == 0 and err == ""
    data, lines = _check_output(out)
    prof = load_profile(path)
    assert data["controllers"] == {name: gains_table(rows) for name, rows in controller_gains(prof).items()}
    from mrm_hil.control.registry import builtin_names

    assert list(data["controllers"]) == list(builtin_names())  # every built-in controller, in the registry's order
    assert data["controllers"]["pd"] == {"stiffness_nm_per_rad": 150.0, "damping_nm_s_per_rad": 10.0}
    assert data["controllers"]["proposed"]["kp_per_s"] == 20.0
    assert data["controllers"]["proposed"]["f_safe_n"] == prof.safety.force_safe_n
    assert data["controllers"]["drc"]["kp_per_s"] == 25.0  # paper.DEFAULT_GAINS over the dataclass's 15
    assert "gains of proposed: from the profile: kp_per_s, inertial_feedforward; f_safe_n = safety.force_safe_n" in out
    assert "gains of pd: from the profile: stiffness_nm_per_rad; defaults: the other 1" in lines
    assert "gains of drc: from the profile: none" in out
    assert "controller in use: proposed" in out and "protocol: mrmcan v1, worst-case bus load 54.4%" in out
    assert any(line.startswith("calibration table: ") and line.endswith(")") for line in lines)
    assert lines[-1] == f"profile g: valid, 2 joints, hash {prof.hash}, plant hash {prof.plant_hash}"
    # what it prints is a profile again, whose gains are the same
    again = _write(tmp_path / "again.json", json.dumps(data))
    assert {n: gains_table(r) for n, r in controller_gains(load_profile(again)).items()} == data["controllers"]


def test_pd_gains_are_what_run_pd_holds_with():
    from mrm_hil.control.factory import PD_GAIN_DEFAULTS, make_controller, pd_gains

    p = load_profile("mrm2").with_overrides(controllers={"pd": {"stiffness_nm_per_rad": 123.0, "damping_nm_s_per_rad": 4.0}})
    hold = make_controller("pd", p)._hold
    assert (hold.kp, hold.kd) == (123.0, 4.0) and pd_gains(p) == {"stiffness_nm_per_rad": 123.0, "damping_nm_s_per_rad": 4.0}
    assert pd_gains(load_profile("mrm2")) == PD_GAIN_DEFAULTS


def test_profile_check_refuses_what_run_refuses_with_the_same_line(tmp_path):
    proto = _bad_profile(tmp_path, lambda s: s.replace('protocol = "mrmcan"', 'protocol = "canopen"'))
    # a one-joint arm for the proposed controller: valid as a profile, refused when run builds the controller
    full = load_profile("mrm2").model_dump(mode="json")
    full.update(name="one", arm=dict(full["arm"], link_length_m=[0.3], link_mass_kg=[2.0], tip_mass_kg=[0.0],
                                     start_pose_rad=[-1.5707893]), joints=full["joints"][:1])
    one = _write(tmp_path / "one.json", json.dumps(full))
    check = _cli("profile", "check", proto)
    run = _cli("run", proto, "--lockstep", "--duration", "0.1", "--log", tmp_path / "proto.mcap")
    assert check[0] == run[0] == 2, (check, run)
    assert check[2] == run[2] and check[2].count("\n") == 1 and check[2].startswith("mrm-hil: error: "), check[2]
    # (run would calibrate the one-joint arm before building the controller: compared with the builder)
    from mrm_hil.control.factory import make_controller

    with pytest.raises(ConfigError) as run_says:
        make_controller("proposed", load_profile(one))
    code, _, err = _cli("profile", "check", one)
    assert (code, err) == (2, f"mrm-hil: error: {run_says.value}\n")


def test_the_force_sensor_of_a_profile_written_before_it_moved_is_read_from_its_old_place(tmp_path):
    # present and node_id describe the hardware ([force_sensor]); a profile that gives them under
    # [emulator.force_sensor], as profiles did, means the same; given in both places, differently, it is refused
    old = tmp_path / "old.toml"
    old.write_text('extends = "mrm2"\nname = "old"\n[emulator.force_sensor]\npresent = false\nnode_id = 0x21\n'
                   "noise_n = 0.0\n")
    p = load_profile(old)
    assert (p.force_sensor.present, p.force_sensor.node_id, p.emulator.force_sensor.noise_n) == (False, 0x21, 0.0)
    both = tmp_path / "both.toml"
    both.write_text('extends = "mrm2"\nname = "both"\n[force_sensor]\npresent = true\n'
                    "[emulator.force_sensor]\npresent = false\n")
    with pytest.raises(ConfigError, match=r"force_sensor.present: given as True and as False under \[emulator.force_sensor\]"):
        load_profile(both)


# -------------------------------------------------------------------- a protocol's own options


@pytest.mark.parametrize("options, must_name", [
    ("", "protocol mit: bus.options.encoder_node_ids: Field required"),
    ("encoder_node_ids = [0x11]", "bus.options.encoder_node_ids: 1 given, one per joint (2) needed"),
    ("encoder_node_ids = [0x11, 0x12]\ntorque_max_nm = 10.0",
     "joint shoulder: torque limit 0.4 N·m x gear ratio 100 = 40 N·m at the output is outside the actuator's torque range"),
    ("encoder_node_ids = [0x11, 0x12]\ntorque_min_nm = -45.0\ntorque_max_nm = 45.0\nreply_id = 0x191",
     "protocol mit: MIT: reply id 0x191 is an actuator's id or one of the CANopen nodes'"),
    ("encoder_node_ids = [0x11, 0x12]\nkp_gain = 3", "bus.options.kp_gain: Extra inputs are not permitted"),
    ("encoder_node_ids = [0x11, 0x12]\nposition_min_rad = 1.0\nposition_max_rad = -1.0",
     "bus.options: position_min_rad must be below position_max_rad"),
], ids=["no-encoders", "encoders-per-joint", "torque-range", "reply-id", "unknown-option", "range-order"])
def test_mit_options_are_checked_with_the_profile(tmp_path, options, must_name):
    text = f'extends = "mrm2"\nname = "bad-mit"\n\n[bus]\nprotocol = "mit"\n\n[bus.options]\n{options}\n'
    assert must_name in _message(_write(tmp_path / "bad-mit.toml", text))


def test_a_protocol_without_options_refuses_them(tmp_path):
    text = 'extends = "mrm2"\nname = "bad-options"\n\n[bus.options]\nreply_id = 5\n'
    assert "protocol mrmcan: takes no bus.options, got reply_id" in _message(_write(tmp_path / "bad.toml", text))


def _drive_eds(tmp_path, edit=lambda text: text) -> Path:
    from mrm_hil.drivers.cia402 import DEFAULT_EDS

    path = tmp_path / "eds" / "drive.eds"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(edit(Path(DEFAULT_EDS).read_text()))
    return path


def _without_section(text: str, section: str) -> str:
    """The EDS text without one [section] (and its sub-index sections)."""
    out, skipping = [], False
    for line in text.splitlines(keepends=True):
        if line.startswith("["):
            name = line.strip()[1:-1]
            skipping = name == section or name.startswith(section + "sub")
        if not skipping:
            out.append(line)
    return "".join(out)


@pytest.mark.parametrize("edit, must_name", [
    (None, "no such file"),
    (lambda text: "[1000]\nParameterName=Device type\n", "not an EDS python canopen can read"),
    (lambda text: _without_section(text, "60E4"), "has no 0x60E4:01 (additional position actual value (the load-side "
                                                  "encoder)), which mrm-hil's CiA 402 host uses"),
], ids=["missing", "malformed", "no-load-side-encoder"])
def test_a_cia402_profile_names_a_drive_eds_that_must_be_readable_and_complete(tmp_path, edit, must_name):
    if edit is not None:
        _drive_eds(tmp_path, edit)
    text = 'extends = "mrm2-cia402"\nname = "lab-drives"\n\n[bus.options]\neds = "eds/drive.eds"\n'
    message = _message(_write(tmp_path / "lab.toml", text))
    assert "bus.options.eds: " in message and must_name in message, message
    assert str(tmp_path / "eds" / "drive.eds") in message  # relative to the profile's folder


def test_the_emulated_drives_are_built_from_the_profiles_eds(tmp_path):
    # the lab's EDS (a name of its own for 0x6076), not the driver's, is the emulated drives' dictionary
    from mrm_hil.drivers.cia402.module import Cia402ModuleLink

    _drive_eds(tmp_path, lambda text: text.replace("ParameterName=Motor rated torque\n",
                                                   "ParameterName=Motor rated torque (this lab's)\n"))
    profile = load_profile(_write(tmp_path / "lab.toml", 'extends = "mrm2-cia402"\nname = "lab-drives"\n\n'
                                  '[bus.options]\neds = "eds/drive.eds"\n'))
    link = Cia402ModuleLink(profile)
    assert link.drives[0].node.object_dictionary[0x6076].name == "Motor rated torque (this lab's)"
