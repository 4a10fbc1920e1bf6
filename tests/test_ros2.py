"""ROS 2 over Zenoh (``--ros2``): rmw_zenoh's keys, tokens, attachments and CDR, without ROS 2.

The references are nobody's on this project: rmw_zenoh's ``docs/design.md`` examples for the
key expressions and liveliness tokens, the published type hash of ``std_msgs/msg/String``,
rosbags' typestore (its own RIHS01 implementation and CDR decoder) for every type and payload,
and a real Zenoh session on 127.0.0.1 (scouting off) subscribing to the exact keys.
"""

from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from tdarc_hil.base.errors import ConfigError, TelemetryError
from tdarc_hil.model.config import robot_from_dict
from tdarc_hil.service.inprocess import run_in_process
from tdarc_hil.telemetry import ros2
from tdarc_hil.telemetry.sink import (
    TelemetryOptions,
    TelemetrySink,
    free_loopback_port,
    zenoh_config,
)
from tests.helpers.robot import scenario, shipped_robot

if os.environ.get("CI") == "true":  # the reference reader is part of the test environment
    from rosbags import typesys
else:
    typesys = pytest.importorskip("rosbags.typesys")

#: std_msgs/msg/String's type hash, as ROS 2 Jazzy publishes it (rmw_zenoh's design.md)
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
STRING_DDS = "std_msgs::msg::dds_::String_"
#: rmw_zenoh's docs/design.md, "Topic and Service name mapping" and "Graph Cache" examples
DESIGN_KEYS = [
    ("/chatter", f"0/chatter/{STRING_DDS}/{STRING_HASH}"),
    ("/robot1/chatter", f"0/robot1/chatter/{STRING_DDS}/{STRING_HASH}"),
]
DESIGN_NODE_TOKEN = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DESIGN_PUB_TOKEN = ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                    f"{STRING_DDS}/{STRING_HASH}/::,7:,:,:,,")
DESIGN_SUB_TOKEN = ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                    f"{STRING_DDS}/{STRING_HASH}/::,10:,:,:,,")


@pytest.fixture(scope="module")
def store() -> Any:
    """rosbags' Jazzy typestore with the project's tdarc_msgs types registered."""
    ts = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    for path in sorted(ros2.MSG_DIR.glob("*.msg")):
        ts.register(typesys.get_types_from_msg(path.read_text(),
                                               f"{ros2.OWN_PACKAGE}/msg/{path.stem}"))
    return ts


def test_the_type_hash_of_std_msgs_string_is_ros_2s() -> None:
    assert ros2.type_hash(ros2.registry(), "std_msgs/msg/String") == STRING_HASH


@pytest.mark.parametrize("name", sorted(ros2.registry().types))
def test_every_type_hash_is_the_one_rosbags_computes(store: Any, name: str) -> None:
    assert ros2.type_hash(ros2.registry(), name) == store.hash_rihs01(name)


def test_keys_and_tokens_are_the_design_documents_examples() -> None:
    for topic, key in DESIGN_KEYS:
        assert ros2.topic_key(0, topic, STRING_DDS, STRING_HASH) == key
    assert ros2.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/",
                           "listener") == DESIGN_NODE_TOKEN
    assert ros2.publisher_token(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "/", "talker",
                                "/chatter", STRING_DDS, STRING_HASH,
                                qos="::,7:,:,:,,") == DESIGN_PUB_TOKEN
    # the QoS published here is the listener's (what `ros2 topic echo` asks for)
    assert DESIGN_SUB_TOKEN.endswith("/" + ros2.QOS_RELIABLE_DEPTH_10)
    assert ros2.registry()["std_msgs/msg/String"].dds_name == STRING_DDS
    # a namespace: in the key as it is, in the tokens mangled
    assert ros2.node_token(0, "z", 0, "/ccub/lab", "n") == "@ros2_lv/0/z/0/0/NN/%/%ccub%lab/n"


def test_the_attachment_is_rmw_zenohs_33_bytes() -> None:
    gid = bytes(range(16))
    raw = ros2.attachment(7, 1_234_567_890_123, gid)
    assert len(raw) == 33 and raw[16] == 16 and raw[17:] == gid
    assert raw[:16] == (7).to_bytes(8, "little") + (1_234_567_890_123).to_bytes(8, "little")
    assert ros2.parse_attachment(raw) == (7, 1_234_567_890_123, gid)
    with pytest.raises(TelemetryError, match="not an rmw_zenoh attachment"):
        ros2.parse_attachment(raw[:-1])


def test_cdr_payloads_decode_in_rosbags(store: Any) -> None:
    reg = ros2.registry()
    js = {"header": {"stamp": {"sec": 1_700_000_000, "nanosec": 5}, "frame_id": "base"},
          "name": ["a", "bc"], "position": [0.5, -1.25], "velocity": [0.0, 2.0],
          "effort": [3.5, -4.0]}
    msg = store.deserialize_cdr(ros2.encode(reg, "sensor_msgs/msg/JointState", js),
                                "sensor_msgs/msg/JointState")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (
        1_700_000_000, 5, "base")
    assert msg.name == ["a", "bc"] and msg.position.tolist() == [0.5, -1.25]
    assert msg.effort.tolist() == [3.5, -4.0]
    diag = {"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": ""}, "status": [
        {"level": 2, "name": "n", "message": "FAULT: x", "hardware_id": "h",
         "values": [{"key": "k", "value": "v"}, {"key": "k2", "value": ""}]}]}
    msg = store.deserialize_cdr(ros2.encode(reg, "diagnostic_msgs/msg/DiagnosticArray", diag),
                                "diagnostic_msgs/msg/DiagnosticArray")
    assert msg.status[0].level == 2 and msg.status[0].message == "FAULT: x"
    assert [(kv.key, kv.value) for kv in msg.status[0].values] == [("k", "v"), ("k2", "")]
    # a payload rosbags writes is the one written here, byte for byte
    assert store.serialize_cdr(msg, "diagnostic_msgs/msg/DiagnosticArray") == ros2.encode(
        reg, "diagnostic_msgs/msg/DiagnosticArray", diag)


@pytest.mark.parametrize(("telemetry", "message"), [
    ({"ros2": 1}, "telemetry.ros2 = 1: must be true or false"),
    ({"ros2_domain_id": 233}, "telemetry.ros2_domain_id = 233: out of range"),
    ({"ros2_namespace": "/9lives"}, 'telemetry.ros2_namespace = "/9lives": must be a ROS 2'),
    ({"ros2_namespace": "a//b"}, "must be a ROS 2 namespace"),
    ({"ros2_joint_states_every": 0}, "telemetry.ros2_joint_states_every = 0: out of range"),
    ({"ros2_gains_every": 1001}, "telemetry.ros2_gains_every = 1001: out of range"),
    ({"ros2_domain": 1}, "telemetry.ros2_domain = 1: unknown key; did you mean ros2_domain_id?"),
], ids=["bool", "domain", "namespace", "double-slash", "every-0", "every-big", "unknown"])
def test_the_telemetry_section_is_checked(telemetry: dict[str, Any], message: str) -> None:
    from tdarc_hil.base.inputs import read_toml
    from tdarc_hil.base.resources import config_path

    data = read_toml(config_path("ccub.toml"))
    data["telemetry"] = telemetry
    with pytest.raises(ConfigError, match=re.escape(message)):
        robot_from_dict(data, "ccub.toml")


def test_options_are_checked() -> None:
    with pytest.raises(TelemetryError, match=r"domain id 300 must be in 0\.\.232"):
        ros2.Ros2Options(domain_id=300)
    with pytest.raises(TelemetryError, match="namespace 'a-b' is not a ROS 2 name"):
        ros2.Ros2Options(namespace="a-b")
    with pytest.raises(TelemetryError, match="--ros2 implies --telemetry"):
        TelemetryOptions(publish=False, ros2=ros2.Ros2Options())


class Ros2Listener:
    """A Zenoh session as a ROS 2 node's would be: samples on <domain>/**, the graph's tokens."""

    def __init__(self, port: int, domain_id: int) -> None:
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[bytes, bytes | None]]] = {}
        self.session = zenoh.open(zenoh_config(mode="client",
                                               connect=[f"tcp/127.0.0.1:{port}"]))
        self.sub = self.session.declare_subscriber(f"{domain_id}/**", self._on)

    def _on(self, sample: Any) -> None:
        att = sample.attachment
        with self.lock:
            self.samples.setdefault(str(sample.key_expr), []).append(
                (sample.payload.to_bytes(), None if att is None else att.to_bytes()))

    def tokens(self, domain_id: int) -> set[str]:
        return {str(r.ok.key_expr)
                for r in self.session.liveliness().get(f"@ros2_lv/{domain_id}/**",
                                                       timeout=5.0) if r.ok is not None}

    def close(self) -> None:
        self.sub.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


@pytest.mark.timeout(120)
def test_a_zenoh_subscriber_on_rmw_zenohs_keys_gets_every_topic(
        store: Any, tmp_path: Path) -> None:
    cfg, sc = shipped_robot(), scenario()
    port = free_loopback_port()
    opts = ros2.Ros2Options(domain_id=7, namespace="/ccub", joint_states_every=10,
                            gains_every=20)
    sink = TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port, ros2=opts),
                               lockstep=True)
    listener = None
    try:
        listener = Ros2Listener(port, 7)
        deadline = time.monotonic() + 10
        while "/diagnostics" not in str(list(listener.samples)) and time.monotonic() < deadline:
            time.sleep(0.05)  # connected: the first status is out
        tokens = listener.tokens(7)
        t_before = time.time_ns()
        run = run_in_process(cfg, sc, 1.5, telemetry=sink)
        t_after = time.time_ns()
        time.sleep(1.0)  # the last samples in flight
    finally:
        sink.close()
        if listener is not None:
            listener.close()
    assert run.daemon.cycle == 1500
    zid = next(t.split("/")[2] for t in tokens)
    reg = ros2.registry()
    h = {name: store.hash_rihs01(name) for name in ros2.TOPICS.values()}
    keys = {
        "joint_states": f"7/ccub/joint_states/sensor_msgs::msg::dds_::JointState_/"
                        f"{h['sensor_msgs/msg/JointState']}",
        "adaptive_gains": f"7/ccub/adaptive_gains/tdarc_msgs::msg::dds_::AdaptiveGains_/"
                          f"{h['tdarc_msgs/msg/AdaptiveGains']}",
        "loop_timing": f"7/ccub/loop_timing/tdarc_msgs::msg::dds_::LoopTiming_/"
                       f"{h['tdarc_msgs/msg/LoopTiming']}",
        "diagnostics": f"7/diagnostics/diagnostic_msgs::msg::dds_::DiagnosticArray_/"
                       f"{h['diagnostic_msgs/msg/DiagnosticArray']}",
    }
    assert set(listener.samples) == set(keys.values())
    qos = ros2.QOS_RELIABLE_DEPTH_10
    assert tokens == {
        f"@ros2_lv/7/{zid}/0/0/NN/%/%ccub/tdarc_hil",
        *(f"@ros2_lv/7/{zid}/0/{k}/MP/%/%ccub/tdarc_hil/{ros2.mangle(fq)}/{key.split('/')[-2]}/"
          f"{key.split('/')[-1]}/{qos}"
          for k, (fq, key) in enumerate(zip(
              ["/ccub/joint_states", "/ccub/adaptive_gains", "/ccub/loop_timing",
               "/diagnostics"], keys.values(), strict=True), start=1)),
    }
    gids = set()
    for key, got in listener.samples.items():
        atts = [ros2.parse_attachment(att) for _, att in got if att is not None]
        assert len(atts) == len(got), f"{key}: a sample without its attachment"
        seqs = [a[0] for a in atts]  # numbered from 1 by each publisher, none lost
        first = 1 if "joint_states" in key or "adaptive_gains" in key else seqs[0]
        assert seqs == list(range(first, first + len(atts))), key
        assert len({a[2] for a in atts}) == 1, key  # one publisher, one GID
        gids.add(atts[0][2])
        assert all(t_before - 5_000_000_000 <= a[1] <= t_after + 5_000_000_000 for a in atts)
    assert len(gids) == 4
    # every cycle % 10 == 0: cycles 0, 10, ..., 1490, decoded by rosbags
    states = [store.deserialize_cdr(p, "sensor_msgs/msg/JointState")
              for p, _ in listener.samples[keys["joint_states"]]]
    assert len(states) == 150
    q, tau = run.recorder.view("q"), run.recorder.view("tau")
    for k, msg in enumerate(states):
        assert msg.name == list(cfg.joint_names)
        np.testing.assert_array_equal(msg.position, q[10 * k])
        assert len(msg.velocity) == 6 and np.isfinite(msg.velocity).all()
        np.testing.assert_array_equal(msg.effort, tau[10 * k])
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in states]
    assert set(np.diff(stamps).tolist()) == {10_000_000}  # lock-step: 10 periods apart
    gains = [store.deserialize_cdr(p, "tdarc_msgs/msg/AdaptiveGains")
             for p, _ in listener.samples[keys["adaptive_gains"]]]
    assert [g.cycle for g in gains] == list(range(0, 1500, 20))
    assert gains[-1].legs == ["right", "left"] and len(gains[-1].beta0_hat) == 2
    timing = [store.deserialize_cdr(p, "tdarc_msgs/msg/LoopTiming")
              for p, _ in listener.samples[keys["loop_timing"]]]
    assert timing and timing[-1].cycle == 1499 and timing[-1].window_cycles == 1000
    diags = [store.deserialize_cdr(p, "diagnostic_msgs/msg/DiagnosticArray")
             for p, _ in listener.samples[keys["diagnostics"]]]
    messages = [d.status[0].message for d in diags]
    assert {"ARMED", "RUNNING", "DISARMED"} <= set(messages), messages
    assert [s.name for s in diags[-1].status] == [
        "tdarc_hil: ccub daemon", "tdarc_hil: ccub leg right", "tdarc_hil: ccub leg left"]
    assert reg["sensor_msgs/msg/JointState"].dds_name in keys["joint_states"]


def test_ros2_flag_and_config_key_turn_it_on_with_the_configs_domain_and_namespace() -> None:
    import argparse
    import dataclasses

    from tdarc_hil.cli.common import add_telemetry_arguments, telemetry_options

    parser = argparse.ArgumentParser()
    add_telemetry_arguments(parser)
    cfg = shipped_robot()
    assert telemetry_options(parser.parse_args([]), cfg) is None  # off by default
    opts = telemetry_options(parser.parse_args(["--ros2"]), cfg)
    assert opts is not None and opts.publish  # --ros2 implies --telemetry
    assert opts.ros2 == ros2.Ros2Options(domain_id=0, namespace="/ccub")
    on = dataclasses.replace(cfg, telemetry=dataclasses.replace(
        cfg.telemetry, ros2=True, ros2_domain_id=42, ros2_namespace="lab/ccub",
        ros2_joint_states_every=1))
    opts = telemetry_options(parser.parse_args([]), on)
    assert opts is not None and opts.ros2 == ros2.Ros2Options(
        domain_id=42, namespace="/lab/ccub", joint_states_every=1)


def test_forged_samples_on_the_namespaces_topics_never_reach_a_subscriber() -> None:
    """The worker's access control refuses puts on its ROS 2 topics' keys (of any type hash)
    from other sessions, as it does on tdarc/<robot>/**; /diagnostics stays every node's."""
    cfg, sc = shipped_robot(), scenario()
    port = free_loopback_port()
    opts = ros2.Ros2Options(domain_id=9, namespace="/ccub")
    with TelemetrySink.start(cfg, sc, TelemetryOptions.for_port(port, ros2=opts),
                             lockstep=True):
        listener = Ros2Listener(port, 9)
        forger = zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            t = {x.topic: x for x in ros2.ros2_topics(opts, "z")}
            js_key = t["/ccub/joint_states"].key
            forged = ros2.encode(ros2.registry(), "sensor_msgs/msg/JointState", {
                "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "forged"},
                "name": [], "position": [], "velocity": [], "effort": []})
            for _ in range(50):
                forger.put(js_key, forged)
                forger.put("9/ccub/joint_states/sensor_msgs::msg::dds_::JointState_/other",
                           forged)
                forger.put("9/diagnostics/forged/type", b"x")  # every node's topic: passes
                time.sleep(0.002)
            deadline = time.monotonic() + 10
            while (not any(k.startswith("9/diagnostics/forged") for k in listener.samples)
                   and time.monotonic() < deadline):
                time.sleep(0.02)
            assert "9/diagnostics/forged/type" in listener.samples  # the forger's works...
            # ...but nothing it put on the namespace's topics was routed to the subscriber
            # (no run: the daemon itself publishes no joint states, only its loop timing)
            assert not any(k.startswith("9/ccub/joint_states/") for k in listener.samples)
            assert any(k.startswith("9/ccub/loop_timing/") for k in listener.samples)
        finally:
            forger.close()  # type: ignore[no-untyped-call]
            listener.close()
