"""Bag recording: rosbag2 v9 + mcap, both readers agree, killed recorder, metadata."""

import json

import pytest
import yaml
from mcap.reader import make_reader
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader

from ibev_energy.monitor import bag as bagio
from ibev_energy.monitor.analyse import analyse_bag
from ibev_energy.monitor.monitor_synth import SynthSpec, synthetic_run, write_synthetic_bag
from ibev_msgs_py import contract, convert


@pytest.mark.parametrize("namespace", ["/", "/car1"])
def test_counts_equal_steps_with_both_readers(tmp_path, namespace):
    spec = SynthSpec(n_steps=250)
    write_synthetic_bag(tmp_path / "bag", spec, namespace=namespace)
    info = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    info = info["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"

    with Reader(tmp_path / "bag") as reader:  # rosbags
        rb = {c.topic: c.msgcount for c in reader.connections}
    with open(next((tmp_path / "bag").glob("*.mcap")), "rb") as f:  # independent mcap reader
        mc = {}
        for _, channel, _ in make_reader(f).iter_messages():
            mc[channel.topic] = mc.get(channel.topic, 0) + 1
    assert bagio.topic_counts(tmp_path / "bag") == rb
    assert bagio.topic_counts(tmp_path / "bag", "mcap") == mc
    for t in contract.loop_topics():
        name = bagio.resolve(namespace, t.name)
        expected = 0 if t.name == contract.GRADE_REFERENCE else spec.n_steps
        assert rb[name] == expected, name
        assert mc.get(name, 0) == expected, name
    assert rb[bagio.resolve(namespace, contract.PROFILE_END)] == 1
    assert {k: v for k, v in rb.items() if v} == mc


def test_chunks_are_zstd_compressed_and_bytes_verbatim(tmp_path):
    spec = SynthSpec(n_steps=40)
    raws = [("/" + t, serialize_message(m)) for t, m in synthetic_run(spec)]
    rec = write_synthetic_bag(tmp_path / "bag", spec, messages=[], close=False)
    for topic, raw in raws:
        rec.write(topic, raw)
    rec.close()
    with open(next((tmp_path / "bag").glob("*.mcap")), "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    got = [(t, bytes(raw)) for t, _, _, raw in bagio.iter_messages(tmp_path / "bag")
           if bagio.contract_name(t) in contract.TOPICS_BY_NAME]
    assert got == raws  # the bytes as received, in arrival order


def test_run_meta_in_custom_data_and_topic(tmp_path):
    spec = SynthSpec(n_steps=10)
    rec = write_synthetic_bag(tmp_path / "bag", spec, run_meta={"model": "IMK-3", "seed": 7})
    assert rec.closed
    info = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    custom = json.loads(info["rosbag2_bagfile_information"]["custom_data"][bagio.CUSTOM_DATA_KEY])
    assert custom["model"] == "IMK-3" and custom["seed"] == 7
    assert bagio.read_run_meta(tmp_path / "bag") == custom
    metas = [bagio.deserialize(raw, ty).data
             for t, ty, _, raw in bagio.iter_messages(tmp_path / "bag")
             if t == "/run_meta"]
    assert [json.loads(m) for m in metas] == [custom]


def test_killed_recorder_bag_readable_up_to_last_chunk(tmp_path):
    spec = SynthSpec(n_steps=300)
    msgs = list(synthetic_run(spec))
    rec = write_synthetic_bag(tmp_path / "bag", spec, messages=[], close=False)
    flushed_steps = 0
    for i, (topic, msg) in enumerate(msgs):
        rec.write(bagio.resolve("/", topic), serialize_message(msg))
        if topic == contract.PLANT_ENERGY:
            k = convert.stamp_of(msg) // spec.dt_ns - 1
            if k % 50 == 49 and k < 200:
                rec.flush()  # what the monitor does once a second
                flushed_steps = k + 1
    # process dies here: no close(), no metadata.yaml, no mcap summary; the OS has the
    # flushed chunks; simulate the lost tail by cutting the file after the last flush
    mcap_file = next((tmp_path / "bag").glob("*.mcap"))
    size_at_flush = mcap_file.stat().st_size
    assert not (tmp_path / "bag" / "metadata.yaml").exists()
    assert flushed_steps == 200 and size_at_flush > 0
    rep, _ = analyse_bag(tmp_path / "bag")
    assert rep["bag_reader"] == "mcap-stream"
    assert rep["steps"] == flushed_steps and rep["missing_steps"] == 0
    assert rep["complete"] is False
    assert rep["E4_Wh"] == pytest.approx(spec.plant_energy(flushed_steps)["E4_J"] / 3600.0)
    # a torn write in the middle of the next chunk: still readable up to the last full chunk
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data + b"\x06" + (10_000).to_bytes(8, "little") + b"\x00" * 100)
    rep2, _ = analyse_bag(tmp_path / "bag")
    assert rep2["bag_truncated"] is True and rep2["steps"] == flushed_steps


def test_flush_bounds_the_pending_chunk(tmp_path):
    spec = SynthSpec(n_steps=400)
    rec = write_synthetic_bag(tmp_path / "bag", spec, messages=[], close=False)
    peak = 0
    for i, (topic, msg) in enumerate(synthetic_run(spec)):
        rec.write(bagio.resolve("/", topic), serialize_message(msg))
        if i % 500 == 499:
            rec.flush()
        peak = max(peak, rec._writer.storage.chunk.bio.tell())
    rec.close()
    assert peak < 500 * 400  # ~500 messages of < 400 bytes, never the whole run
    assert bagio.topic_counts(tmp_path / "bag")["/plant/motor"] == 400


def test_recorder_refuses_existing_path(tmp_path):
    (tmp_path / "bag").mkdir()
    with pytest.raises(Exception, match="exists"):
        bagio.BagRecorder(tmp_path / "bag", bagio.recorded_topics(), {})


@pytest.mark.parametrize("topic,ns,expected", [
    ("/plant/motor", None, "plant/motor"),
    ("/car1/plant/energy", "/car1", "plant/energy"),
    ("/car1/plant/energy", None, "plant/energy"),
    ("/car1/run_meta", None, "run_meta"),
    ("/other/topic", None, None),
])
def test_contract_name(topic, ns, expected):
    assert bagio.contract_name(topic, ns) == expected


def test_deserialize_tolerates_rclpy_padding():
    msg = convert.labelled_to_msg(5, ["a", "b"], [1.0, 2.0])  # empty velocity/effort
    raw = serialize_message(msg)
    out = bagio.deserialize(raw, "sensor_msgs/msg/JointState")
    assert list(out.name) == ["a", "b"] and list(out.position) == [1.0, 2.0]
    with pytest.raises(ValueError, match="encapsulation"):
        bagio.deserialize(b"\x05\x05\x00\x00", "sensor_msgs/msg/JointState")


@pytest.mark.parametrize("namespace", ["/", "/car1"])
def test_each_connection_offers_its_contract_qos(tmp_path, namespace):
    from rosbags.interfaces import QosDurability, QosReliability

    write_synthetic_bag(tmp_path / "bag", SynthSpec(n_steps=5), namespace=namespace)
    with Reader(tmp_path / "bag") as reader:  # read back from metadata.yaml / mcap
        qos = {bagio.contract_name(c.topic): c.ext.offered_qos_profiles for c in reader.connections}
    for name, profiles in qos.items():
        assert len(profiles) == 1, name
        spec = bagio.RUN_META_QOS if name == bagio.RUN_META_TOPIC else contract.topic(name).qos
        (q,) = profiles
        assert q.depth == spec.depth, name
        assert (q.durability == QosDurability.TRANSIENT_LOCAL) == \
            (spec.durability == "transient_local"), name
        assert q.reliability == QosReliability.RELIABLE, name
    # the latched ones: a replay's late joiner still gets the end of the profile
    assert qos[contract.PROFILE_END][0].durability == QosDurability.TRANSIENT_LOCAL
    assert qos[bagio.RUN_META_TOPIC][0].durability == QosDurability.TRANSIENT_LOCAL
    assert qos[contract.JOINT_STATES][0].durability == QosDurability.VOLATILE


def test_bag_qos_maps_best_effort_and_unknown_topics(monkeypatch):
    from rosbags.interfaces import QosReliability

    best = contract.QosSpec(reliability="best_effort", depth=3)
    monkeypatch.setattr(contract, "topic", lambda name: contract.Topic(
        name, "std_msgs/msg/Header", "x", "", "", "", qos=best))
    q = bagio.bag_qos("/car1/plant/motor")
    assert q.reliability == QosReliability.BEST_EFFORT and q.depth == 3
    q = bagio.bag_qos("/not/a/contract/topic")  # no contract row: the loop QoS
    assert q.reliability == QosReliability.RELIABLE and q.depth == contract.LOOP_QOS.depth
