"""``ibev-check-driver``: the driver contract checker (``ibev_energy.monitor.driver_check``).

The core is fed constructed streams: a good driver (every check ok) and, per check, one
counter-example that breaks exactly that check. The ``--bag`` mode runs on bags written by
``ibev_energy.monitor.monitor_synth.write_synthetic_bag``; the live mode (slow) listens to the
contract-only driver of ``tests/test_ros_swap.py`` in a process of its own.
"""

import dataclasses
import json
import math
import sys
from pathlib import Path

import pytest

from ibev_msgs_py import contract, convert, jsonio, procs, validate
from ibev_energy.monitor import driver_check as dc
from ibev_energy.monitor import driver_check_cli as cli
from ibev_energy.monitor.driver_check import CheckConfig, DriverCheck, Endpoint

RATE_HZ = 50.0
DT_NS = contract.dt_ns_from_rate(RATE_HZ)
T0_NS = 1_700_000_000_123_456_789  # a driver's wall clock: not a multiple of the period
N_STEPS = 100
TESTS = Path(__file__).resolve().parent


@dataclasses.dataclass(frozen=True)
class Driver:
    """A constructed first-order driver at duty 0.5 (motoring), 50 Hz, 2 s.

    Each field is a defect switch of one counter-example; the defaults are the good driver.
    """

    n_steps: int = N_STEPS
    battery_sign: float = 1.0  # -1: the paper sign on BatteryState (flipped)
    off_grid_step: int = -1  # this joint_states stamp 2/5 period late
    duplicate_step: int = -1  # joint_states of this step sent twice
    skip_step: int = -1  # joint_states of this step never sent
    nan_step: int = -1  # plant/motor x (i_m) NaN at this step
    soc_percent_step: int = -1  # percentage in percent at this step (rejected by the nodes)
    speed_kmh: bool = False  # twist.linear.x in km/h (implausible, accepted by the nodes)
    speed_type: str = contract.topic(contract.VEHICLE_SPEED).msg_type
    drop: tuple = ()  # topics never sent
    swap_motor_yz: bool = False  # plant/motor y and z swapped
    joints: tuple = ("motor", "wheel")
    offset_topic: str = ""  # this topic stamped 8 ms after the others (2/5 period)
    burst: bool = False  # every message received twice as fast as the rate
    extra: tuple = ()  # sim-only topics it also publishes
    start: str = "first"  # plant/start: "first" (the first sample's stamp), "none", "late"
                          # (after the first sample), "off_grid" (2/5 period off), "twice"

    def messages(self):
        """(topic, msgtype, recv_ns, message) in publishing order."""
        t0 = T0_NS - 1_000_000  # the first sample's stamp (its jitter is -1 ms)
        starts = {"first": [t0], "none": [], "late": [t0 + DT_NS], "twice": [t0, t0 + DT_NS],
                  "off_grid": [t0 - DT_NS * 2 // 5]}[self.start]
        for t in starts:
            yield (contract.PLANT_START, contract.topic(contract.PLANT_START).msg_type, T0_NS,
                   convert.start_to_msg(t))
        for k in range(self.n_steps):
            t = T0_NS + k * DT_NS + ((k * 7919) % 2001 - 1000) * 1000  # +-1 ms jitter
            v = 20.0 * (1.0 - math.exp(-k * DT_NS * 1e-9 / 1.5))
            i_m, v_m, v_b = 25.0, 36.0, 72.0 - 0.01 * k
            i_b = 1.1 * v_m * i_m / v_b  # the paper sign: > 0 discharging; 10 % losses
            recv = T0_NS + k * (DT_NS // 2 if self.burst else DT_NS) + 1_000_000

            def stamp(topic):
                return t + (8_000_000 if topic == self.offset_topic else 0)

            out = []
            if k != self.skip_step:
                late = DT_NS * 2 // 5 if k == self.off_grid_step else 0
                ts = stamp(contract.JOINT_STATES) + late
                n_j = len(self.joints)
                speeds = ([8.0 * v, v / 0.3] + [0.0] * n_j)[:n_j]
                msg = convert.joint_states_to_msg(ts, list(self.joints), [math.nan] * n_j,
                                                  speeds, [12.5] + [math.nan] * (n_j - 1))
                out.append((contract.JOINT_STATES, msg))
                if k == self.duplicate_step:
                    out.append((contract.JOINT_STATES, msg))
            soc = 0.9 - 1e-5 * k
            bat = convert.battery_to_msg(stamp(contract.BATTERY), v_b, self.battery_sign * i_b,
                                         soc, capacity_ah=100.0, temp_c=25.0)
            if k == self.soc_percent_step:
                bat.percentage = 100.0 * soc
            out.append((contract.BATTERY, bat))
            y, z = (v_b, v_m) if self.swap_motor_yz else (v_m, v_b)
            out.append((contract.MOTOR, convert.motor_to_msg(
                stamp(contract.MOTOR), math.nan if k == self.nan_step else i_m, y, z)))
            speed = convert.speed_to_msg(stamp(contract.VEHICLE_SPEED),
                                         v * 3.6 * 1.5 if self.speed_kmh else v)
            out.append((contract.VEHICLE_SPEED, speed))
            if contract.PLANT_ENERGY in self.extra:
                out.append((contract.PLANT_ENERGY, convert.energy_to_msg(t, {"E4_J": 1.0 * k})))
            for topic, msg in out:
                if topic in self.drop:
                    continue
                msgtype = (self.speed_type if topic == contract.VEHICLE_SPEED
                           else contract.topic(topic).msg_type)
                yield topic, msgtype, recv, msg


def good_endpoints(**change):
    """Contract QoS for every driver topic, one publisher each, and the driver's
    subscriptions; ``change`` replaces entries."""
    pubs = {t: [Endpoint("/vehicle_driver", contract.topic(t).msg_type, "reliable", "volatile",
                         None)] for t in dc.DRIVER_TOPICS}
    pubs[dc.START_TOPIC] = [Endpoint("/vehicle_driver", contract.topic(dc.START_TOPIC).msg_type,
                                     "reliable", "transient_local", None)]
    subs = {contract.COMMAND: [Endpoint("/vehicle_driver",
                                        contract.topic(contract.COMMAND).msg_type,
                                        "reliable", "volatile")],
            contract.PROFILE_END: [Endpoint("/vehicle_driver",
                                            contract.topic(contract.PROFILE_END).msg_type,
                                            "reliable", "transient_local")]}
    for key, value in change.items():
        (subs if key in subs else pubs)[key] = value
    return pubs, subs


def run_check(driver=Driver(), pubs=None, subs=None, source="listen", **cfg):
    pubs_d, subs_d = good_endpoints()
    chk = DriverCheck(CheckConfig(rate_hz=cfg.pop("rate_hz", RATE_HZ), source=source, **cfg))
    for t, eps in (pubs_d if pubs is None else pubs).items():
        chk.publishers(t, eps)
    for t, eps in (subs_d if subs is None else subs).items():
        chk.subscribers(t, eps)
    for topic, msgtype, recv, msg in driver.messages():
        chk.feed(topic, msgtype, recv, msg)
    return chk.report(listened_s=2.0)


def failures(rep):
    return [(r["topic"], r["check"]) for r in rep["rows"] if r["status"] == "FAIL"]


def detail(rep, topic, check):
    (r,) = [r for r in rep["rows"] if (r["topic"], r["check"]) == (topic, check)]
    return r["detail"]


# --------------------------------------------------------------------------- the good driver
def test_good_driver_every_check_ok():
    rep = run_check()
    assert failures(rep) == [], dc.format_table(rep)
    assert rep["ok"] is True and dc.exit_status(rep) == 0
    checks = {(r["topic"], r["check"]): r["status"] for r in rep["rows"]}
    for topic in dc.DRIVER_TOPICS:
        for check in ("present", "publishers", "type", "rate", "stamp_grid", "stamp_order",
                      "common_grid", "finite", "range", "fields", "qos"):
            assert checks[(topic, check)] == "ok", (topic, check)
    assert checks[(contract.BATTERY, "battery_sign")] == "ok"
    assert checks[(contract.MOTOR, "v_b_match")] == "ok"
    assert checks[(contract.COMMAND, "subscribed")] == "ok"
    assert checks[(contract.PROFILE_END, "subscribed")] == "ok"
    assert checks[(contract.PLANT_STATE, "present")] == "skip"  # optional, not published
    assert checks[(dc.START_TOPIC, "start")] == "ok" and checks[(dc.START_TOPIC, "qos")] == "ok"
    assert "the first plant/joint_states sample heard is step 0" in detail(
        rep, dc.START_TOPIC, "start")
    fig = rep["topics"][contract.JOINT_STATES]
    assert fig["count"] == N_STEPS and fig["missing_steps"] == 0
    assert fig["rate_hz_stamps"] == pytest.approx(RATE_HZ, rel=1e-3)  # +-1 ms over 2 s
    assert fig["rate_hz_received"] == pytest.approx(RATE_HZ, rel=1e-9)
    # +-1 ms jitter around a grid whose origin (the first stamp) is itself 1 ms early
    assert 1_000_000 < fig["max_grid_offset_ns"] <= 2_000_000
    # the power balance: V_b i_b = 1.1 V_m i_m at every sample
    assert "median V_b i_b / V_m i_m = 1.1" in detail(rep, contract.BATTERY, "battery_sign")
    text = dc.format_table(rep)
    assert text.splitlines()[-1] == f"all {len(rep['rows'])} checks ok"


def test_report_is_strict_json_and_rows_have_the_four_fields():
    rep = run_check()
    back = json.loads(jsonio.dumps(rep))
    assert back["rows"] and all(set(r) == {"topic", "check", "status", "detail"}
                                for r in back["rows"])
    assert {r["status"] for r in back["rows"]} <= set(dc.STATUSES)


# --------------------------------------------------------------------------- one defect each
COUNTER_EXAMPLES = [
    # (name, driver, endpoint changes, the one (topic, check) that must fail, words in detail)
    ("stamp off the grid", Driver(off_grid_step=40), {},
     (contract.JOINT_STATES, "stamp_grid"), "off the 20 ms grid"),
    ("flipped battery-current sign", Driver(battery_sign=-1.0), {},
     (contract.BATTERY, "battery_sign"), "flipped"),
    ("NaN", Driver(nan_step=30), {}, (contract.MOTOR, "finite"), "vector.x (i_m) is NaN"),
    ("value rejected by the nodes", Driver(soc_percent_step=10), {},
     (contract.BATTERY, "range"), "percentage = 89.99"),
    ("implausible value", Driver(speed_kmh=True), {},
     (contract.VEHICLE_SPEED, "range"), "speed_mps = "),
    ("wrong type", Driver(speed_type="geometry_msgs/msg/Vector3Stamped"), {},
     (contract.VEHICLE_SPEED, "type"), "accepted geometry_msgs/msg/TwistStamped"),
    ("missing topic", Driver(drop=(contract.VEHICLE_SPEED,)),
     {contract.VEHICLE_SPEED: []}, (contract.VEHICLE_SPEED, "present"), "no publisher"),
    ("wrong QoS", Driver(),
     {contract.MOTOR: [Endpoint("/vehicle_driver", "geometry_msgs/msg/Vector3Stamped",
                                "best_effort", "volatile", None)]},
     (contract.MOTOR, "qos"), "reliability best_effort"),
    ("duplicate stamp", Driver(duplicate_step=20), {},
     (contract.JOINT_STATES, "stamp_order"), "step 20 already received"),
    ("a step without a sample", Driver(skip_step=20), {},
     (contract.JOINT_STATES, "stamp_order"), "1 step(s) without a sample, first steps 20..20"),
    ("a topic on another grid", Driver(offset_topic=contract.MOTOR), {},
     (contract.MOTOR, "common_grid"), "not on the grid of plant/joint_states"),
    ("received faster than the rate", Driver(burst=True), {},
     [(t, "rate") for t in dc.DRIVER_TOPICS], "received at 100 Hz"),
    ("no plant/start", Driver(start="none"), {dc.START_TOPIC: []},
     (dc.START_TOPIC, "start"), "realtime nodes hold every sample until it comes"),
    ("plant/start after the first sample", Driver(start="late"), {},
     (dc.START_TOPIC, "start"), "the nodes reject samples before t_0 as stale"),
    ("plant/start off the grid", Driver(start="off_grid"), {},
     (dc.START_TOPIC, "start"), "off the grid t_0 + k dt"),
    ("two different starts", Driver(start="twice"), {},
     (dc.START_TOPIC, "start"), "2 starts with different stamps"),
    ("plant/start not latched", Driver(),
     {dc.START_TOPIC: [Endpoint("/vehicle_driver", "std_msgs/msg/Header", "reliable",
                                "volatile", None)]},
     (dc.START_TOPIC, "qos"), "durability volatile"),
    ("plant/motor y and z swapped", Driver(swap_motor_yz=True), {},
     (contract.MOTOR, "v_b_match"), "plant/motor z = 36.0 V"),
    ("joint missing", Driver(joints=("motor",)), {},
     (contract.JOINT_STATES, "fields"), "['wheel'] missing"),
    ("unknown joint", Driver(joints=("motor", "wheel", "rear")), {},
     (contract.JOINT_STATES, "fields"), "joint 'rear'"),
    ("sim-only topic", Driver(extra=(contract.PLANT_ENERGY,)), {},
     (contract.PLANT_ENERGY, "sim_only"), "instead of integrating"),
    ("two publishers", Driver(),
     {contract.BATTERY: [Endpoint("/vehicle_driver", "sensor_msgs/msg/BatteryState",
                                  "reliable", "volatile"),
                         Endpoint("/plant", "sensor_msgs/msg/BatteryState", "reliable",
                                  "volatile")]},
     (contract.BATTERY, "publishers"), "2 publishers (/plant, /vehicle_driver)"),
    ("end not latched", Driver(),
     {contract.PROFILE_END: [Endpoint("/vehicle_driver", "std_msgs/msg/Header", "reliable",
                                      "volatile")]},
     (contract.PROFILE_END, "subscribed"), "durability volatile"),
    ("no command subscription", Driver(), {contract.COMMAND: []},
     (contract.COMMAND, "subscribed"), "does not take the controller's commands"),
]

@pytest.mark.parametrize("name,driver,change,want,words", COUNTER_EXAMPLES,
                         ids=[c[0] for c in COUNTER_EXAMPLES])
def test_each_defect_fails_exactly_its_check(name, driver, change, want, words):
    pubs, subs = good_endpoints(**change)
    rep = run_check(driver, pubs, subs)
    want = want if isinstance(want, list) else [want]
    assert failures(rep) == want, dc.format_table(rep)
    assert words in detail(rep, *want[0]), detail(rep, *want[0])
    assert rep["ok"] is False and dc.exit_status(rep) == 1


def test_battery_power_below_the_motors_fails_the_balance():
    # the right sign, but a battery current a tenth of what it is (a scaled sensor)
    rep = run_check(Driver(battery_sign=0.1))
    assert failures(rep) == [(contract.BATTERY, "battery_sign")]
    assert "median 0.11 x the motor's electrical power" in detail(rep, contract.BATTERY,
                                                                  "battery_sign")


def test_inconsistent_battery_sign_fails():
    drv = Driver()
    chk = DriverCheck(CheckConfig(rate_hz=RATE_HZ, source="bag"))
    for topic, msgtype, recv, msg in drv.messages():
        k = (convert.stamp_of(msg) - T0_NS + DT_NS // 2) // DT_NS
        if topic == contract.BATTERY and k % 2:
            msg.current = -msg.current  # every other sample flipped
        chk.feed(topic, msgtype, recv, msg)
    rep = chk.report()
    assert failures(rep) == [(contract.BATTERY, "battery_sign")]
    assert "inconsistent: discharging in only 50 of 100" in detail(rep, contract.BATTERY,
                                                                  "battery_sign")


def test_battery_sign_needs_motoring_samples():
    # a vehicle standing still (i_m = 0): the sign cannot be judged, said as a skip, not ok
    chk = DriverCheck(CheckConfig(rate_hz=RATE_HZ, source="bag"))
    for topic, msgtype, recv, msg in Driver().messages():
        if topic == contract.MOTOR:
            msg.vector.x = 0.0
        chk.feed(topic, msgtype, recv, msg)
    rep = chk.report()
    rows = {(r["topic"], r["check"]): r for r in rep["rows"]}
    assert rows[(contract.BATTERY, "battery_sign")]["status"] == "skip"
    assert "drive the motor" in rows[(contract.BATTERY, "battery_sign")]["detail"]
    assert rep["ok"] is True  # a skip does not fail


def test_rate_is_judged_on_the_publish_times_where_known():
    # live, the middleware gives each message's send time: a burst on the receiving side
    # (here: everything received at twice the rate) is the checker's machine, not the driver
    def feed(chk, sent_of):
        for topic, msgtype, recv, msg in Driver(burst=True).messages():
            chk.feed(topic, msgtype, recv, msg, sent_ns=sent_of(convert.stamp_of(msg)))
        return chk.report(listened_s=2.0)

    pubs, subs = good_endpoints()

    def checker():
        chk = DriverCheck(CheckConfig(rate_hz=RATE_HZ))
        for t, eps in pubs.items():
            chk.publishers(t, eps)
        for t, eps in subs.items():
            chk.subscribers(t, eps)
        return chk

    rep = feed(checker(), lambda stamp: stamp + 500_000)  # sent on the sample's clock
    assert failures(rep) == []
    assert "received 100 Hz (not judged: the receiving side)" in detail(rep, contract.MOTOR,
                                                                       "rate")
    assert rep["topics"][contract.MOTOR]["rate_hz_published"] == pytest.approx(RATE_HZ, rel=0.01)
    # sent at twice the rate (a driver whose stamps say 50 Hz but which publishes at 100 Hz)
    rep = feed(checker(), lambda stamp: T0_NS + (stamp - T0_NS) // 2)
    assert failures(rep) == [(t, "rate") for t in dc.DRIVER_TOPICS]
    assert "published at 100" in detail(rep, contract.MOTOR, "rate")


def test_wrong_rate_is_seen_in_the_stamps():
    # a 50 Hz driver checked against --rate-hz 100: half the grid's steps have no sample
    rep = run_check(rate_hz=100.0)
    assert (contract.JOINT_STATES, "rate") in failures(rep)
    assert "samples per second of stamp time" in detail(rep, contract.JOINT_STATES, "rate")
    assert (contract.JOINT_STATES, "stamp_order") in failures(rep)


def test_no_driver_every_topic_missing():
    rep = DriverCheck(CheckConfig(rate_hz=RATE_HZ)).report(listened_s=3.0)
    assert sorted(failures(rep)) == sorted(
        [(t, "present") for t in dc.DRIVER_TOPICS] + [(t, "subscribed") for t in
                                                      dc.SUBSCRIBED_TOPICS]
        + [(dc.START_TOPIC, "start")])
    assert "no publisher and no message in 3.0 s" in detail(rep, contract.MOTOR, "present")
    assert dc.exit_status(rep) == 1


def test_a_publisher_that_sends_nothing_is_named():
    pubs, subs = good_endpoints()
    chk = DriverCheck(CheckConfig(rate_hz=RATE_HZ))
    for t, eps in pubs.items():
        chk.publishers(t, eps)
    rep = chk.report(listened_s=3.0)
    assert "1 publisher(s) (/vehicle_driver" in detail(rep, contract.BATTERY, "present")


def test_hint_names_the_other_namespace():
    chk = DriverCheck(CheckConfig(rate_hz=RATE_HZ))
    chk.elsewhere(contract.MOTOR, ["/car1/plant/motor"])
    rep = chk.report(listened_s=1.0)
    assert "found as /car1/plant/motor" in detail(rep, contract.MOTOR, "present")


def test_sim_mode_allows_the_simulation_topics():
    rep = run_check(Driver(extra=(contract.PLANT_ENERGY,)), time_mode="sim", source="bag")
    assert failures(rep) == []
    assert detail(rep, contract.PLANT_ENERGY, "present") == f"{N_STEPS} message(s)"


def test_raw_bytes_are_decoded_like_messages():
    from rclpy.serialization import serialize_message  # the bytes a raw subscription gets

    chk = DriverCheck(CheckConfig(rate_hz=RATE_HZ, source="bag"))
    for topic, msgtype, recv, msg in Driver().messages():
        chk.feed(topic, msgtype, recv, serialize_message(msg))
    chk.feed(contract.MOTOR, "geometry_msgs/msg/Vector3Stamped", recv + 1, b"\x00\x01junk")
    rep = chk.report()
    assert failures(rep) == [(contract.MOTOR, "type")]
    assert "do not decode as geometry_msgs/msg/Vector3Stamped" in detail(rep, contract.MOTOR,
                                                                         "type")


def test_a_topic_of_undecodable_bytes_fails_its_type_only():
    chk = DriverCheck(CheckConfig(rate_hz=RATE_HZ, source="bag"))
    for topic, msgtype, recv, msg in Driver().messages():
        chk.feed(topic, msgtype, recv, b"\x00\x01junk" if topic == contract.MOTOR else msg)
    rep = chk.report()
    assert failures(rep) == [(contract.MOTOR, "type")]
    assert [r["check"] for r in rep["rows"] if r["topic"] == contract.MOTOR] == [
        "present", "type", "qos"]


def test_plausible_ranges_lie_within_the_nodes_limits():
    # between the two a value passes every node but is flagged here; never the other way
    for kind, (lo, hi, reason) in dc.PLAUSIBLE.items():
        l_lo, l_hi = validate.LIMITS[dc.LIMITS_KIND[kind]]
        assert l_lo <= lo < hi <= l_hi, kind
        assert reason
    assert dc.PLAUSIBLE["soc_frac"][:2] == (0.0, 1.0)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="rate_hz must be in"):
        CheckConfig(rate_hz=0.0)
    with pytest.raises(ValueError, match="time_mode: 'fast' is not accepted"):
        CheckConfig(time_mode="fast")


# --------------------------------------------------------------------------- --bag
def _bag(tmp_path, name, messages=None, n_steps=60):
    from ibev_energy.monitor.monitor_synth import SynthSpec, synthetic_run, write_synthetic_bag

    spec = SynthSpec(n_steps=n_steps)
    path = tmp_path / name
    write_synthetic_bag(path, spec, messages=None if messages is None else messages(
        synthetic_run(spec)))
    return path


def test_bag_of_the_synthetic_run_is_all_ok(tmp_path, capsys):
    path = _bag(tmp_path, "good")
    assert cli.main(["--bag", str(path), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] is True and rep["time_mode"] == "sim" and rep["rate_hz"] == 100.0
    rows = {(r["topic"], r["check"]): r["status"] for r in rep["rows"]}
    assert rows[(contract.BATTERY, "battery_sign")] == "ok"
    assert rows[(contract.MOTOR, "qos")] == "ok"  # the bag's offered_qos_profiles
    assert rows[(contract.PLANT_ENERGY, "present")] == "ok"  # a simulation may publish it
    assert rep["topics"][contract.MOTOR]["count"] == 60


def test_bag_with_a_flipped_battery_sign_fails(tmp_path, capsys):
    def flip(messages):
        for topic, msg in messages:
            if topic == contract.BATTERY:
                msg.current = -msg.current
            yield topic, msg

    path = _bag(tmp_path, "flipped", flip)
    assert cli.main(["--bag", str(path)]) == 1
    out = capsys.readouterr().out
    fails = [line for line in out.splitlines() if "  FAIL  " in line]
    assert len(fails) == 1 and "plant/battery" in fails[0] and "battery_sign" in fails[0]
    assert "flipped" in fails[0]
    assert out.splitlines()[-1].startswith("1 of ")


def test_bag_checked_as_a_vehicle_fails_the_simulation_topics(tmp_path, capsys):
    path = _bag(tmp_path, "as_vehicle", n_steps=20)
    assert cli.main(["--bag", str(path), "--time-mode", "realtime", "--json"]) == 1
    rep = json.loads(capsys.readouterr().out)
    fails = {(r["topic"], r["check"]) for r in rep["rows"] if r["status"] == "FAIL"}
    # clock and plant/energy published; log times of a lock-step run are not the rate
    assert {(contract.CLOCK, "sim_only"), (contract.PLANT_ENERGY, "sim_only")} <= fails
    assert {c for _, c in fails} <= {"sim_only", "rate"}


def test_usage_errors_exit_2(tmp_path, capsys):
    assert _exit(["--bag", str(tmp_path / "nothing")]) == 2
    assert _exit(["--listen", "-1"]) == 2
    assert _exit(["--rate-hz", "0", "--bag", str(tmp_path)]) == 2
    assert _exit(["--listen", "1", "--bag", str(tmp_path)]) == 2
    assert "ibev-check-driver" in capsys.readouterr().err


def _exit(argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    return exc.value.code


# --------------------------------------------------------------------------- --listen (live)
DRIVER_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from ibev_msgs_py.ros import run_nodes
import test_ros_swap
sys.exit(run_nodes([lambda: test_ros_swap.FirstOrderDriver(expected_sample_subscribers=1)],
                   args=sys.argv, process=True))
"""
NS = "/car1"


@pytest.mark.slow
@pytest.mark.ros
def test_listen_to_a_live_driver(tmp_path, ros_env, ros_context, spin_until):
    """The contract driver of test_ros_swap in /car1: checked in / every topic is missing
    (exit 1, with the namespace it was found in); checked in /car1 every check is ok."""
    rclpy = pytest.importorskip("rclpy")
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState

    from ibev_msgs_py.ros import topic_qos

    exe = Path(sys.executable).parent / "ibev-check-driver"
    script = tmp_path / "driver.py"
    script.write_text(DRIVER_SCRIPT.format(tests=str(TESTS)))
    driver = procs.Child([sys.executable, str(script), "--ros-args", "-r", f"__ns:={NS}"],
                         env=ros_env(), log_dir=tmp_path, name="driver")
    node = rclpy.create_node("commander", namespace=NS, context=ros_context)
    try:
        # the controller's part: a constant duty, so that the motor takes power
        cmd = node.create_publisher(Vector3Stamped, contract.COMMAND, topic_qos(contract.COMMAND))
        speeds = []
        sub = node.create_subscription(
            JointState, contract.JOINT_STATES,
            lambda m: speeds.append(convert.joint_states_from_msg(m).motor_speed_radps),
            topic_qos(contract.JOINT_STATES))
        ex = rclpy.executors.SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        spin_until(ex, lambda: speeds and speeds[-1] > 1.0, "the driver moving",
                   timeout_s=300.0, each=lambda: cmd.publish(
                       convert.command_to_msg(0, 0.5, 0.5, 0.0)))
        node.destroy_subscription(sub)

        # 10 s: where the topics are is learnt from the graph, whose discovery took 1.0-1.1 s
        # at load 3 (first_message_after_s) and more than 3 s at load 8 (a fresh-clone run)
        wrong = procs.run([str(exe), "--listen", "10", "--rate-hz", "50", "--json"], 120.0,
                          env=ros_env(), log_dir=tmp_path / "root", name="check-root")
        assert wrong.returncode == 1, wrong.describe()
        rep = json.loads(wrong.stdout)
        assert {(r["topic"], r["check"]) for r in rep["rows"] if r["status"] == "FAIL"} == (
            {(t, "present") for t in dc.DRIVER_TOPICS} | {(t, "subscribed") for t in
                                                           dc.SUBSCRIBED_TOPICS}
            | {(dc.START_TOPIC, "start")})
        assert f"found as {NS}/plant/motor" in detail(rep, contract.MOTOR, "present")
        assert 10.0 <= rep["listened_s"] < 40.0  # the listen time, not a wait for a driver
        assert wrong.group_members() == []

        check = procs.run([str(exe), "--listen", "3", "--rate-hz", "50", "--namespace", NS,
                           "--json"], 300.0, env=ros_env(), log_dir=tmp_path / "ns",
                          name="check-ns")
        rep = json.loads(check.stdout)
        assert check.returncode == 0, (dc.format_table(rep) + "\n" + check.describe() + "\n"
                                       + driver.describe())
        rows = {(r["topic"], r["check"]): r for r in rep["rows"]}
        assert rows[(contract.BATTERY, "battery_sign")]["status"] == "ok"
        # latched: heard although the driver started long before the checker
        assert rows[(dc.START_TOPIC, "start")]["status"] == "ok"
        assert rows[(contract.JOINT_STATES, "publishers")]["detail"] == \
            f"one publisher: {NS}/vehicle_driver"
        assert f"{NS}/vehicle_driver" in rows[(contract.COMMAND, "subscribed")]["detail"]
        # 3 s at 50 Hz from the first message is 150; a topic may match a little later, and
        # a loaded machine runs the driver late: what counts is a stream, not its length
        assert rep["topics"][contract.MOTOR]["count"] >= 10
        assert rep["topics"][contract.MOTOR]["rate_hz_published"] == pytest.approx(50.0, rel=0.1)
        assert 3.0 <= rep["listened_s"] < 9.0  # at most 3 s for discovery, 3 s, 2 s drain
        assert check.group_members() == []
        ex.shutdown()
    finally:
        node.destroy_node()
        driver.stop()
    assert driver.returncode is not None and driver.group_members() == []
